"""training.run on CPU: a few steps on synthetic data, checkpoint + resume, and DDP (gloo) gradients."""
import json
import os
import time

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from training import run
from tun3d.model import TUN3D

TINY = ["synthetic", "--config", "synthetic_small", "--synthetic-train", "2", "--synthetic-val", "1",
        "--synthetic-points", "15000", "--batch-size", "2", "--workers", "0", "--device", "cpu",
        "--val-every", "0"]


def _log(out):
    with open(os.path.join(out, "log.jsonl")) as f:
        return [json.loads(line) for line in f]


def test_train_checkpoint_resume(tmp_path):
    out = str(tmp_path / "run")
    data = ["--out", out]
    # 6 steps on the same 2 scenes (repeat 3): the model fits them, the loss goes down
    run.main(TINY + data + ["--epochs", "2", "--repeat", "3", "--milestones", "100", "--lr", "3e-3",
                            "--max-steps", "4"])
    steps = [r for r in _log(out) if "loss" in r]
    assert [r["step"] for r in steps] == [1, 2, 3, 4]
    assert all(r["data_s"] >= 0 and r["step_s"] > 0 for r in steps)
    state = torch.load(os.path.join(out, "last.pt"), weights_only=True)
    assert state["step"] == 4 and state["epoch"] == 1  # epoch 0 finished (3 steps), epoch 1 was cut
    assert os.path.isfile(os.path.join(out, "model.safetensors"))

    # resumed with the milestone moved to epoch 1: the redone epoch runs at lr x0.1
    run.main(TINY + data + ["--epochs", "2", "--repeat", "3", "--milestones", "1", "--lr", "3e-3",
                            "--resume"])
    steps = [r for r in _log(out) if "loss" in r]
    assert [r["step"] for r in steps][4:] == [5, 6, 7]  # epoch 1 redone in full after the cut
    assert [r["lr"] for r in steps] == pytest.approx([3e-3] * 4 + [3e-4] * 3)
    assert steps[-1]["loss"] < steps[0]["loss"]


def test_init_from_a_model_file(tmp_path):
    first = str(tmp_path / "first")
    run.main(TINY + ["--out", first, "--max-steps", "1"])
    start = os.path.join(first, "model.safetensors")
    # lr 0: the fine-tuning run keeps the parameters it started from (BN statistics still move)
    second = str(tmp_path / "second")
    run.main(TINY + ["--out", second, "--max-steps", "1", "--init", start, "--lr", "0"])
    a, b = (TUN3D.from_checkpoint(os.path.join(d, "model.safetensors")) for d in (first, second))
    for (name, p), q in zip(a.named_parameters(), b.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=0, msg=name)
    with pytest.raises(SystemExit, match="config differs"):
        run.main(TINY + ["--out", str(tmp_path / "third"), "--init", start, "--set", "n_z_quantiles=5"])
    with pytest.raises(SystemExit, match="only one"):
        run.main(TINY + ["--out", second, "--init", start, "--resume"])


def test_resume_without_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="last.pt"):
        run.main(TINY + ["--out", str(tmp_path / "none"), "--resume"])


def test_missing_data_root_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="data-root"):
        run.main(["scannet", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="does not exist"):
        run.main(["scannet", "--data-root", str(tmp_path / "nowhere"), "--out", str(tmp_path)])


def test_bad_config_override_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="bogus"):
        run.main(TINY + ["--out", str(tmp_path), "--set", "bogus=1"])
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        run.main(TINY + ["--out", str(tmp_path), "--set", "wall_param"])
    assert not os.path.exists(tmp_path / "synthetic-data")  # checked before any data is made


def test_each_epoch_draws_new_augmentations(tmp_path):
    """With dataloader workers, epoch e's scenes come from set_epoch(e), not from epoch 0 again."""
    args = run.parse_args(TINY + ["--workers", "1", "--out", str(tmp_path), "--synthetic-points", "3000"])
    roots = run.data_roots(args, str(tmp_path))
    loader, sampler, train_sets, _ = run.build_loaders(args, roots, run.Dist("cpu"))
    seen = []
    for epoch in range(2):
        run.set_epoch(loader, sampler, train_sets, epoch)
        seen.append({s["name"]: s["points"] for batch in loader for s in batch})
    assert seen[0].keys() == seen[1].keys()
    for name in seen[0]:
        assert not np.array_equal(seen[0][name], seen[1][name])
    # the (persistent) worker drew exactly what the dataset gives here for epoch 1
    direct = {s["name"]: s["points"] for s in (loader.dataset[i] for i in range(len(loader.dataset)))}
    for name, points in direct.items():
        np.testing.assert_array_equal(seen[1][name], points)


def _scenes():
    from tun3d.data.synthetic import generate_scene
    return [generate_scene(seed, max_points=8000) for seed in (3, 4)]


def _grads(model):
    return {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None}


def _ddp_worker(rank, world, init_file, out_file):
    from tun3d.model import TUN3D
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    torch.manual_seed(0)
    model = TUN3D.from_config("synthetic_small").eval()  # BN on running stats: per-sample maths
    net = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
    net(_scenes()[rank : rank + 1])["loss"].backward()
    if rank == 0:
        torch.save(_grads(model), out_file)
    dist.destroy_process_group()


def test_ddp_gloo_matches_one_process(tmp_path):
    """Two gloo ranks with one scene each average to the gradients of one process with both."""
    from tun3d.model import TUN3D
    out_file = str(tmp_path / "grads.pt")
    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "init"), out_file), nprocs=2, join=True)
    torch.manual_seed(0)
    model = TUN3D.from_config("synthetic_small").eval()
    model(_scenes())["loss"].backward()
    single, ddp = _grads(model), torch.load(out_file, weights_only=True)
    assert single.keys() == ddp.keys() and len(single) > 10
    for name in single:
        torch.testing.assert_close(ddp[name], single[name], rtol=1e-4, atol=1e-6, msg=name)


def _eval_worker(rank, world, init_file, model_file, out_file):
    from eval.run import evaluate_scenes
    from tun3d.data.synthetic import SCANNET18
    from tun3d.model import TUN3D
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    metrics = evaluate_scenes(TUN3D.from_checkpoint(model_file), _scenes(), SCANNET18,
                              rank=rank, world=world, progress=False)
    if rank == 0:
        torch.save(metrics, out_file)
    dist.destroy_process_group()


def test_distributed_evaluation_matches_one_process(tmp_path, tiny_model_path):
    """Two gloo ranks, one scene each, merge into the metrics of one process over both scenes."""
    from eval.run import evaluate_scenes
    from tun3d.data.synthetic import SCANNET18
    from tun3d.model import TUN3D
    out_file = str(tmp_path / "metrics.pt")
    mp.spawn(_eval_worker, args=(2, str(tmp_path / "init"), tiny_model_path, out_file), nprocs=2, join=True)
    merged = torch.load(out_file, weights_only=False)
    single = evaluate_scenes(TUN3D.from_checkpoint(tiny_model_path), _scenes(), SCANNET18, progress=False)
    assert merged["n_scenes"] == single["n_scenes"] == 2
    for key in ("mAP@0.25", "mAP@0.5", "AP@0.25", "AP@0.5", "layout_f1"):
        np.testing.assert_equal(merged[key], single[key], err_msg=key)  # NaN AP (no GT) == NaN


def test_fit_schedule_scales_the_recipe():
    # 2 epochs took 1.5 min, 0.5 min each from now: (15 - 1.5) / 0.5 = 27 more epochs
    assert run.fit_schedule(15.0, 1.5, 0.5, 2, 12, [8, 11]) == (29, [19, 27])
    assert run.fit_schedule(15.0, 14.9, 0.5, 2, 12, [8, 11]) == (2, [1, 2])  # nothing more fits
    assert run.fit_schedule(15.0, 16.0, 0.5, 3, 12, [8, 11]) == (3, [2, 3])  # over budget already


def test_fit_minutes_plans_saves_and_stops(tmp_path):
    out = str(tmp_path / "run")
    base = TINY + ["--out", out, "--repeat", "1", "--fit-minutes", "30"]
    run.main(base + ["--max-steps", "3"])          # 1 step per epoch: the plan comes after epoch 2
    plan = [r for r in _log(out) if "plan" in r]
    assert [r["epoch_end"] for r in plan] == [2]
    plan = plan[0]["plan"]
    assert plan["epochs"] > 2
    assert plan["milestones"] == [max(1, round(m * plan["epochs"] / 12)) for m in (8, 11)]
    state = torch.load(os.path.join(out, "last.pt"), weights_only=True)
    assert state["plan"] == plan and state["minutes"] > 0

    # resumed with a budget the earlier run already used up: one step, then it stops
    spent = state["minutes"]
    run.main(TINY + ["--out", out, "--repeat", "1", "--fit-minutes", str(spent), "--resume"])
    steps = [r["step"] for r in _log(out) if "loss" in r]
    assert steps == [1, 2, 3, 4]
    state = torch.load(os.path.join(out, "last.pt"), weights_only=True)
    assert state["plan"] == plan and state["minutes"] > spent


def test_minutes_count_the_data_setup(tmp_path, monkeypatch):
    # the minutes a run spends before its first step (here a data setup made 1.5 s slower) count
    # toward --max-minutes / --fit-minutes and the minutes kept in last.pt
    real_data_roots = run.data_roots

    def slow_data_roots(args, out):
        time.sleep(1.5)
        return real_data_roots(args, out)
    monkeypatch.setattr(run, "data_roots", slow_data_roots)
    out = str(tmp_path / "run")
    run.main(TINY + ["--out", out, "--repeat", "1", "--max-steps", "1"])
    state = torch.load(os.path.join(out, "last.pt"), weights_only=True)
    step_s = sum(r["step_s"] + r["data_s"] for r in _log(out) if "loss" in r)
    assert state["minutes"] * 60 >= 1.5 + step_s


class _BlasThreads(torch.utils.data.Dataset):
    def __len__(self):
        return 1

    def __getitem__(self, i):
        from threadpoolctl import threadpool_info
        return [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"], os.nice(0)


def test_loader_workers_run_one_blas_thread_at_lower_priority():
    loader = torch.utils.data.DataLoader(_BlasThreads(), num_workers=1, collate_fn=list,
                                         worker_init_fn=run.loader_worker_init)
    [[(threads, niceness)]] = list(loader)
    assert threads and all(n == 1 for n in threads), threads
    assert niceness == min(19, os.nice(0) + run.LOADER_WORKER_NICENESS)


def test_training_on_a_gpu_keeps_one_host_thread_unless_asked(monkeypatch):
    before = torch.get_num_threads()
    try:
        monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
        torch.set_num_threads(2)
        run.limit_host_threads(torch.device("cpu"))  # the CPU is where the model works: untouched
        assert torch.get_num_threads() == 2
        run.limit_host_threads(torch.device("cuda", 0))  # only the device type is read
        assert torch.get_num_threads() == run.GPU_TRAINING_THREADS == 1
        torch.set_num_threads(2)
        monkeypatch.setenv("OMP_NUM_THREADS", "2")  # the user's choice wins
        run.limit_host_threads(torch.device("cuda", 0))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_set_milestones_counts_the_ones_already_passed():
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.SGD([param], lr=1.0)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, [10], gamma=0.1)
    for _ in range(3):
        optimizer.step()
        scheduler.step()
    run.set_milestones(optimizer, scheduler, [2, 5])     # at epoch 3: one milestone behind
    assert optimizer.param_groups[0]["lr"] == pytest.approx(0.1)
    for lr in (0.1, 0.01):                               # epochs 4 and 5
        optimizer.step()
        scheduler.step()
        assert optimizer.param_groups[0]["lr"] == pytest.approx(lr)


@pytest.mark.parametrize("method, ahead", [("forward", False), ("prepare", False), ("prepare", True)])
def test_out_of_memory_names_the_batch(tmp_path, monkeypatch, method, ahead):
    # in the step, or in the batch's prepare (on the background thread where ``ahead``)
    def out_of_memory(self, batch):
        raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")

    monkeypatch.setattr(TUN3D, method, out_of_memory)
    monkeypatch.setitem(run.PREPARE_AHEAD, "cpu", ahead)
    with pytest.raises(SystemExit) as exc:
        run.main(TINY + ["--out", str(tmp_path)])
    message = str(exc.value)
    assert "out of memory at step 1 on a batch of 2 scenes" in message
    assert message.count(" points)") == 2 and "--batch-size (now 2)" in message
    assert "--synthetic-points" in message and "Tried to allocate 2.00 GiB" in message
    assert ("--no-prepare-ahead" in message) == ahead
    # other runtime errors are not taken for memory
    assert run.is_out_of_memory(RuntimeError("DefaultCPUAllocator: can't allocate memory: 8 GB"))
    assert not run.is_out_of_memory(RuntimeError("shapes do not match"))


def test_non_finite_loss_names_the_step_and_scenes(tmp_path, monkeypatch):
    forward = TUN3D.forward

    def nan_forward(self, batch):
        losses = forward(self, batch)
        return {**losses, "loss": losses["loss"] * float("nan")}

    monkeypatch.setattr(TUN3D, "forward", nan_forward)
    with pytest.raises(SystemExit) as exc:
        run.main(TINY + ["--out", str(tmp_path)])
    message = str(exc.value)
    assert message.startswith("error: non-finite loss nan at step 1 (scenes ")
    assert sorted(message[message.index("(scenes ") + 8:-1].split(", ")) == ["synthetic000000",
                                                                              "synthetic000001"]


def test_a_training_step_on_a_prepared_batch_waits_for_nothing(device, no_device_waits):
    """``train_step`` on a prepared batch (bf16 on CUDA: network, TUN3D losses, backward, clipping,
    fused AdamW) never waits for the device; its values are read afterwards."""
    from tun3d.data.synthetic.generator import generate_scene
    scenes = [{k: v for k, v in generate_scene(seed, shape="rect", max_points=3000,
                                               points_spacing=0.03).items()
               if k in ("name", "points", "boxes", "labels", "walls", "classes")} for seed in (3, 4)]
    torch.manual_seed(0)
    model = TUN3D.from_config("synthetic_small", backbone_planes=(16, 32, 32, 32),
                              backbone_blocks=(1, 1, 1, 1), neck_channels=32).to(device).train()
    optimizer = run.build_optimizer(model.parameters(), 1e-4, 1e-4)
    use_amp = device.type == "cuda"
    run.train_step(model, optimizer, model.prepare(scenes), use_amp, 10.0).read()  # the plan
    batch = model.prepare(scenes)
    with no_device_waits():
        values = run.train_step(model, optimizer, batch, use_amp, 10.0)
    loss, grad_norm, terms = values.read()
    assert np.isfinite(loss) and grad_norm > 0 and terms["bbox_loss"] > 0


def test_a_step_is_read_back_once_the_next_is_queued(tmp_path, monkeypatch):
    """The loop reads a step's values (the host's one wait for the device) after queueing the next
    step, and the epoch's last step's at the epoch's end; the log keeps each step's own values."""
    events, train_step = [], run.train_step

    def logged_step(*args, **kwargs):
        values = train_step(*args, **kwargs)
        n = sum(e[0] == "step" for e in events) + 1
        events.append(("step", n))
        read = values.read

        def logged_read():
            events.append(("read", n))
            loss, grad_norm, terms = read()
            events.append(("loss", n, loss))
            return loss, grad_norm, terms
        values.read = logged_read
        return values

    monkeypatch.setattr(run, "train_step", logged_step)
    out = str(tmp_path / "run")
    run.main(TINY + ["--out", out, "--repeat", "3", "--max-steps", "3"])  # one epoch
    assert [e[:2] for e in events if e[0] != "loss"] == [
        ("step", 1), ("step", 2), ("read", 1), ("step", 3), ("read", 2), ("read", 3)]
    logged = [r for r in _log(out) if "loss" in r]
    assert [(r["step"], r["loss"]) for r in logged] == [e[1:] for e in events if e[0] == "loss"]


@pytest.mark.parametrize("args, phrase", [
    (["--batch-size", "0"], "--batch-size must be >= 1, got 0"),
    (["--workers", "-1"], "--workers must be >= 0"),
    (["--epochs", "0"], "--epochs must be >= 1"),
    (["--synthetic-train", "0"], "--synthetic-train must be >= 1"),
    (["--lr", "-1"], "--lr must be >= 0"),
    (["--lr", "nan"], "--lr must be >= 0"),
    (["--lr", "inf"], "--lr must be >= 0"),
    (["--clip", "0"], "--clip must be a positive number"),
    (["--fit-minutes", "-3"], "--fit-minutes must be a positive number"),
    (["--weight-decay", "nan"], "--weight-decay must be >= 0"),
    (["--milestones", "0", "5"], "--milestones must be epochs >= 1"),
])
def test_out_of_range_numbers_exit_with_a_message(args, phrase):
    with pytest.raises(SystemExit) as exc:
        run.parse_args(["synthetic", *args])
    assert str(exc.value.code).startswith("error:") and phrase in str(exc.value.code)
    run.parse_args(["synthetic"])  # the defaults pass


def test_the_fused_training_optimizer_steps_as_torchs_default_adamw():
    gen = torch.Generator().manual_seed(0)
    start = [torch.randn(64, 32, generator=gen), torch.randn(32, generator=gen)]
    grads = [[torch.randn(p.shape, generator=gen) for p in start] for _ in range(3)]
    results = []
    for make in (lambda ps: run.build_optimizer(ps, 1e-2, 1e-4),
                 lambda ps: torch.optim.AdamW(ps, lr=1e-2, weight_decay=1e-4)):
        params = [torch.nn.Parameter(p.clone()) for p in start]
        optimizer = make(params)
        for step_grads in grads:
            for p, g in zip(params, step_grads):
                p.grad = g.clone()
            optimizer.step()
        results.append([p.detach() for p in params])
    fused, default = results
    assert run.build_optimizer([torch.nn.Parameter(torch.zeros(1))], 1e-3, 0.0).defaults["fused"]
    for a, b, p0 in zip(fused, default, start):
        assert not torch.equal(a, p0)                       # the steps moved the parameters
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)  # one fp32 update, another order


def test_prepared_batches_prepare_the_next_batch_during_the_step():
    import threading
    started = {i: threading.Event() for i in range(3)}

    def prepare(item):
        started[item].set()
        return (item * 10, threading.current_thread().name)

    out = []
    for item, (value, thread) in run.prepared_batches(range(3), prepare, torch.device("cpu")):
        out.append((item, value))
        assert thread.startswith("prepare") and thread != threading.current_thread().name
        if item == 0:  # the first step runs alone (it loads the kernels and records the plan)
            time.sleep(0.05)
            assert not started[1].is_set()
        elif item < 2:  # later, the next batch's prepare runs while this batch's step would
            assert started[item + 1].wait(timeout=30)
    assert out == [(0, 0), (1, 10), (2, 20)]
    assert list(run.prepared_batches([], prepare, torch.device("cpu"))) == []

    def failing(item):
        if item == 1:
            raise ValueError("bad scene 1")
        return item
    batches = run.prepared_batches(range(3), failing, torch.device("cpu"))
    assert next(batches) == (0, 0)
    with pytest.raises(ValueError, match="bad scene 1"):
        next(batches)
    # closed early (the training loop's break): the prepare under way ends, no thread is left
    batches = run.prepared_batches(range(5), prepare, torch.device("cpu"))
    next(batches)
    batches.close()
    assert not any(t.name.startswith("prepare") for t in threading.enumerate())


def test_preparing_ahead_trains_as_preparing_in_the_step(tmp_path, monkeypatch):
    monkeypatch.setitem(run.PREPARE_AHEAD, "cpu", True)  # off on CPUs by default
    losses = []
    for extra in ([], ["--no-prepare-ahead"]):
        out = str(tmp_path / f"run{len(losses)}")
        run.main(TINY + ["--out", out, "--max-steps", "2", "--repeat", "2"] + extra)
        losses.append([(r["step"], r["loss"]) for r in _log(out) if "loss" in r])
    assert len(losses[0]) == 2 and losses[0] == losses[1]


def test_prepared_batches_on_the_device_give_the_losses_of_preparing_in_the_step(device):
    """On CUDA the prepares run on another stream: the losses of batches prepared ahead equal the
    losses of the same batches prepared in the step (same seeds for the random voxel colours)."""
    from tun3d.data.synthetic import generate_scene
    scenes = [generate_scene(s, shape="rect", max_points=3000, points_spacing=0.03) for s in range(4)]
    for s in scenes:
        s["points"] = torch.as_tensor(s["points"])
    batches = [scenes[:2], scenes[2:], scenes[1:3]]
    torch.manual_seed(0)
    model = TUN3D.from_config("synthetic_small").to(device).train()
    losses = []
    for ahead in (True, False):
        torch.manual_seed(1)
        items = (run.prepared_batches(batches, model.prepare, torch.device(device)) if ahead
                 else ((b, model.prepare(b)) for b in batches))
        losses.append(torch.stack([model(batch)["loss"].detach() for _, batch in items]).cpu())
    torch.testing.assert_close(losses[0], losses[1], rtol=1e-5, atol=0)
