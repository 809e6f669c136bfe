"""Train TUN3D: ``python -m training.run DATASET [--data-root DIR] [options]``.

DATASET is one of scannet, s3dis, scannet_s3dis, structured3d, synthetic. ``synthetic`` needs no
data root: it generates its scenes (seeded) into ``<out>/synthetic-data`` on first use.

Defaults follow the authors' recipe: AdamW lr 1e-3, weight decay 1e-4, 12 epochs, lr x0.1 at epochs
8 and 11, gradient clipping at L2 norm 10, batch 16, the dataset repeated (``--repeat``) per epoch.
Every epoch writes ``<out>/last.pt`` atomically (``--resume`` continues its schedule), logs JSONL to
``<out>/log.jsonl`` (one record per step: lr, loss terms, grad norm, ``data_s`` spent waiting for the
loader and for the batch's prepare (collate and kernel maps; on a GPU made on a background thread
during the step before unless ``--no-prepare-ahead``) and ``step_s``, the time between two steps'
read-backs (a step's share of the loop: its values are read once the next step is queued, so the
host queues a step while the device finishes the one before); one per epoch with the means;
TensorBoard too when installed) and, every ``--val-every`` epochs, evaluates mAP and layout F1 on
the validation split. Started by ``torchrun``, it trains with DDP (NCCL on GPU, gloo on CPU),
shards the data, synchronises BatchNorm and lets rank 0 alone write files.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import itertools
import json
import math
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
import torch.distributed as dist
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from eval.run import evaluate_model
from tun3d.data.dataset import build_dataset
from tun3d.model import TUN3D

DATASETS = ("scannet", "s3dis", "scannet_s3dis", "structured3d", "synthetic")
# per dataset: (config name, reader datasets, repeat, val split)
RECIPES = {
    "scannet": ("scannet", ("scannet",), 15, "val"),
    "s3dis": ("s3dis", ("s3dis",), 13, "val"),
    "scannet_s3dis": ("scannet_s3dis", ("scannet", "s3dis"), 15, "val"),
    "structured3d": ("structured3d", ("structured3d",), 7, "val"),
    "synthetic": ("synthetic", ("synthetic",), 1, "val"),
}


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m training.run", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", choices=DATASETS, help="what to train on")
    p.add_argument("--data-root", action="append", default=None,
                   help="root of a dataset tree (give it twice for scannet_s3dis: scannet first); "
                        "not needed for synthetic")
    p.add_argument("--config", default=None, help="model config name (default: the dataset's own)")
    p.add_argument("--out", default=None, help="run folder (default runs/<dataset>)")
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--milestones", type=int, nargs="*", default=[8, 11],
                   help="epochs at which the learning rate is multiplied by 0.1 (may change on "
                        "--resume; scaled by --fit-minutes)")
    p.add_argument("--batch-size", type=int, default=16, help="scenes per step (global, over all ranks)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--clip", type=float, default=10.0, help="gradient clipping, L2 norm")
    p.add_argument("--repeat", type=int, default=None, help="dataset repeats per epoch (recipe default)")
    p.add_argument("--workers", type=int, default=min(4, os.cpu_count() or 1), help="dataloader workers")
    p.add_argument("--val-every", type=int, default=1, help="validate every N epochs (0: never)")
    p.add_argument("--val-scenes", type=int, default=None, help="validate on at most N scenes")
    p.add_argument("--max-steps", type=int, default=None, help="stop after N optimizer steps (smoke runs)")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="stop (after checkpointing) when this process has run this many minutes "
                        "(counted from its start: data generation and loader start-up included)")
    p.add_argument("--fit-minutes", type=float, default=None,
                   help="fit the whole run into this many minutes of wall time, every process of it "
                        "counted from its start (synthetic data generation, start-up and "
                        "checkpoints included): after the second epoch, --epochs becomes what fits "
                        "at that epoch's time (its validation, if it had one, spread over "
                        "--val-every epochs) and the milestones scale with it; the plan and the "
                        "minutes spent live in last.pt, so --resume continues both")
    p.add_argument("--resume", action="store_true", help="continue from <out>/last.pt")
    p.add_argument("--init", default=None, metavar="MODEL",
                   help="start from the weights of a TUN3D model file (fine-tuning: optimizer and schedule "
                        "start fresh); its config must be the run's")
    p.add_argument("--device", default=None, help="cuda or cpu (default: cuda when available)")
    p.add_argument("--no-amp", action="store_true", help="disable mixed precision on GPU")
    p.add_argument("--no-prepare-ahead", action="store_true",
                   help="on a GPU, collate each batch and build its kernel maps in its own step, "
                        "not on a background thread during the step before (on a CPU always so)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--synthetic-train", type=int, default=200, help="synthetic: training scenes")
    p.add_argument("--synthetic-val", type=int, default=50, help="synthetic: validation scenes")
    p.add_argument("--synthetic-points", type=int, default=100_000, help="synthetic: points per scene")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="model config overrides, e.g. --set n_z_quantiles=5 wall_param=pq")
    args = p.parse_args(argv)
    check_args(args)
    return args


_AT_LEAST = {"epochs": 1, "batch_size": 1, "lr": 0, "weight_decay": 0, "repeat": 1, "workers": 0,
             "val_every": 0, "val_scenes": 1, "max_steps": 1, "synthetic_train": 1, "synthetic_val": 1,
             "synthetic_points": 1}  # lr 0 is allowed: fine-tuning BN statistics only
_POSITIVE = ("clip", "max_minutes", "fit_minutes")


def check_args(args):
    """Exit with a message naming the option for a number out of its range (argparse checks only
    that it is a number); options left at None are not checked."""
    def option(name):
        return "--" + name.replace("_", "-")
    for name, low in _AT_LEAST.items():
        value = getattr(args, name)
        if value is not None and not (value >= low and math.isfinite(value)):
            sys.exit(f"error: {option(name)} must be >= {low}, got {value}")
    for name in _POSITIVE:
        value = getattr(args, name)
        if value is not None and not (value > 0 and math.isfinite(value)):
            sys.exit(f"error: {option(name)} must be a positive number, got {value}")
    if any(m < 1 for m in args.milestones):
        sys.exit(f"error: --milestones must be epochs >= 1, got {args.milestones}")


# ---------------------------------------------------------------------------------------- setup

class Dist:
    """Rank, world size and device of this process (one process when not started by torchrun)."""

    def __init__(self, device_arg):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        use_cuda = torch.cuda.is_available() if device_arg is None else device_arg.startswith("cuda")
        self.device = torch.device(f"cuda:{local}" if use_cuda else "cpu")
        if use_cuda:
            torch.cuda.set_device(self.device)
        if self.world > 1:
            dist.init_process_group("nccl" if use_cuda else "gloo")

    @property
    def main(self):
        return self.rank == 0

    def any(self, flag: bool) -> bool:
        """True on every rank when ``flag`` is true on any (ranks must stop at the same step)."""
        if self.world == 1:
            return flag
        t = torch.tensor([float(flag)], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item())

    def mean(self, values: dict) -> dict:
        """Average a dict of floats over ranks."""
        if self.world == 1:
            return values
        t = torch.tensor(list(values.values()), dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return dict(zip(values, (t / self.world).tolist()))

    def close(self):
        if self.world > 1:
            dist.destroy_process_group()


def data_roots(args, out):
    """One root per reader dataset of the recipe; synthetic trees are generated on demand."""
    readers = RECIPES[args.dataset][1]
    if args.dataset == "synthetic" and not args.data_root:
        from tun3d.data.synthetic import ensure_synthetic_tree
        root = os.path.join(out, "synthetic-data")
        ensure_synthetic_tree(root, {"train": (args.synthetic_train, args.seed),
                                     "val": (args.synthetic_val, args.seed + 1_000_000)},
                              max_points=args.synthetic_points)
        return [root]
    if not args.data_root:
        sys.exit(f"error: {args.dataset} needs --data-root (one per dataset: {', '.join(readers)})")
    if len(args.data_root) != len(readers):
        sys.exit(f"error: {args.dataset} needs {len(readers)} --data-root values "
                 f"({', '.join(readers)}), got {len(args.data_root)}")
    for root in args.data_root:
        if not os.path.isdir(root):
            sys.exit(f"error: data root {root!r} does not exist")
    return args.data_root


def build_loaders(args, roots, ddp):
    readers = RECIPES[args.dataset][1]
    repeat = args.repeat or RECIPES[args.dataset][2]
    try:
        train_sets = [build_dataset(name, root, "train", seed=args.seed) for name, root in zip(readers, roots)]
        val_sets = [build_dataset(name, root, RECIPES[args.dataset][3]) for name, root in zip(readers, roots)]
    except (FileNotFoundError, ValueError) as err:
        sys.exit(f"error: {err}")
    train = torch.utils.data.ConcatDataset([torch.utils.data.ConcatDataset([d] * repeat) for d in train_sets])
    if ddp.world > 1 and args.batch_size % ddp.world:
        sys.exit(f"error: --batch-size {args.batch_size} is not divisible by {ddp.world} processes")
    sampler = torch.utils.data.DistributedSampler(train, ddp.world, ddp.rank, shuffle=True, seed=args.seed)
    # persistent workers (not restarted every epoch) still draw each epoch's augmentations: the
    # datasets keep their epoch in shared memory
    loader = torch.utils.data.DataLoader(
        train, batch_size=args.batch_size // ddp.world, sampler=sampler, num_workers=args.workers,
        collate_fn=shared_points, drop_last=len(train) >= args.batch_size,
        persistent_workers=args.workers > 0, worker_init_fn=loader_worker_init)
    return loader, sampler, train_sets, val_sets


def shared_points(scenes: list) -> list:
    """The loader's collate (it runs in the worker): the batch's scenes with their points as torch
    tensors, which reach the training process through shared memory; numpy arrays would be pickled
    through a pipe (16 scenes of 100k points: 38 MB per batch). Nothing is pinned: pinning would be
    one more host copy of the batch, and the batch collate copies each scene's points from these
    tensors straight into one device tensor."""
    return [dict(s, points=torch.from_numpy(np.ascontiguousarray(s["points"]))) for s in scenes]


LOADER_WORKER_NICENESS = 10  # added to the loader workers' niceness (0: same priority)


def loader_worker_init(_worker_id=None):
    """DataLoader worker start: one BLAS thread (torch already takes one) and a lower CPU priority.

    The transforms' thin [N,3] x [3,3] products would otherwise start a full OpenBLAS pool in every
    worker, and its spinning threads starve the other workers and the training process (2 workers
    on 2 cores: the loader took 2.4x the wall time). The lower priority lets the training process
    take a core back from a worker at once. (The 2.2x slower GPU steps while workers produced
    came from the training process's own thread pool: ``limit_host_threads``; the niceness on
    its own is not measured there.)"""
    threadpool_limits(1)
    if LOADER_WORKER_NICENESS:
        os.nice(LOADER_WORKER_NICENESS)


GPU_TRAINING_THREADS = 1  # torch CPU threads of a training process whose model is on a GPU


def limit_host_threads(device: torch.device) -> None:
    """On a GPU, run the training process's few CPU torch ops (the batch collate's per-scene means
    on the host points) on one thread, unless ``OMP_NUM_THREADS`` asks otherwise. A parallel region
    waits for its slowest thread, and with the loader's workers busy on the same cores one of its
    threads is often queued behind a worker. On an H100 host (16 threads before) a step of 16 scenes
    took 266 ms while 12 workers produced, 160 ms on one thread (bench/README.md)."""
    if device.type == "cuda" and "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(GPU_TRAINING_THREADS)


def set_epoch(loader, sampler, datasets, epoch):
    sampler.set_epoch(epoch)
    for d in datasets:
        d.set_epoch(epoch)


# ------------------------------------------------------------------------------------ checkpoints

def init_weights(model, path, resume):
    """Load the parameters and buffers of the model file ``path`` into ``model`` (same config)."""
    if resume:
        sys.exit("error: --init starts a new run; --resume continues one: give only one of them")
    try:
        start = TUN3D.from_checkpoint(path)
    except (OSError, ValueError) as err:
        sys.exit(f"error: --init {path}: {err}")
    if start.config != model.config:
        sys.exit(f"error: --init {path} holds a {start.config.name!r} model whose config differs from this "
                 f"run's {model.config.name!r} (pass --config {start.config.name} and the same --set overrides)")
    model.load_state_dict(start.state_dict())


def is_out_of_memory(err: BaseException) -> bool:
    """torch's out-of-memory error (CUDA), Python's MemoryError, or an allocator's RuntimeError
    (torch on the CPU, Warp)."""
    text = str(err).lower()
    return isinstance(err, (torch.cuda.OutOfMemoryError, MemoryError)) or (
        isinstance(err, RuntimeError) and any(
            phrase in text for phrase in ("out of memory", "can't allocate memory", "failed to allocate")))


def out_of_memory_message(err: BaseException, scenes: list, step: int, args, ahead: bool) -> str:
    """What ran out of memory: the batch's scenes and their points, and what to lower (and, with
    batches prepared ahead, that the next batch's memory is held during each step)."""
    sizes = ", ".join(f"{s['name']} ({len(s['points']):,} points)" for s in scenes)
    total = sum(len(s["points"]) for s in scenes)
    cap = "--synthetic-points" if args.dataset == "synthetic" else "fewer points per scene"
    reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return (f"error: out of memory at step {step + 1} on a batch of {len(scenes)} scenes, "
            f"{total:,} points in all: {sizes}. Lower --batch-size (now {args.batch_size}) or use "
            f"{cap}{' or --no-prepare-ahead (a step holds the next batch too)' if ahead else ''}. "
            f"({reason})")


def exit_on_out_of_memory(run, scenes: list, step: int, args, ahead: bool):
    """``run()``; where it runs out of memory, exit with :func:`out_of_memory_message`."""
    try:
        return run()
    except (RuntimeError, MemoryError) as err:
        if not is_out_of_memory(err):
            raise
        sys.exit(out_of_memory_message(err, scenes, step, args, ahead))


def fit_schedule(budget_min: float, spent_min: float, epoch_min: float, done: int, epochs: int,
                 milestones: list) -> tuple[int, list]:
    """The epoch count and milestones that end a run within ``budget_min`` minutes: ``done`` epochs
    took ``spent_min`` minutes and each further one takes ``epoch_min``; the recipe's ``epochs``
    and ``milestones`` scale to the new count (milestones at least 1)."""
    total = done + max(0, int((budget_min - spent_min) / max(epoch_min, 1e-6)))
    return total, [max(1, round(m * total / epochs)) for m in milestones]


def set_milestones(optimizer, scheduler, milestones: list) -> None:
    """Move a MultiStepLR's milestones mid-run; the learning rate becomes what the new schedule
    gives at the scheduler's epoch (milestones already passed count)."""
    scheduler.milestones = collections.Counter(milestones)
    decays = sum(m <= scheduler.last_epoch for m in milestones)
    for group, base_lr in zip(optimizer.param_groups, scheduler.base_lrs):
        group["lr"] = base_lr * scheduler.gamma ** decays


def save_checkpoint(path, model, optimizer, scheduler, epoch, step, minutes, plan):
    state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
             "scheduler": scheduler.state_dict(), "epoch": epoch, "step": step,
             "minutes": minutes, "plan": plan, "config": model.config.to_dict()}
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)  # atomic: a crash leaves the previous checkpoint intact


class JsonlLog:
    def __init__(self, out, enabled):
        self.enabled = enabled
        self.file = open(os.path.join(out, "log.jsonl"), "a") if enabled else None
        self.tb = None
        if enabled:
            with contextlib.suppress(ImportError):
                from torch.utils.tensorboard import SummaryWriter
                self.tb = SummaryWriter(os.path.join(out, "tb"))

    def write(self, record: dict):
        if not self.enabled:
            return
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and k not in ("step", "epoch"):
                    self.tb.add_scalar(k, v, record.get("step", 0))


# ------------------------------------------------------------------------------------------ train

def build_optimizer(params, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """The training AdamW, fused: one multi-tensor kernel updates every parameter (CPU box,
    ``scannet`` config's 14.8M parameters: 10.4-10.7 ms a step against 29.0-31.7 for torch's
    default implementation and ~61 for its foreach one)."""
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)


# per device type: whether the training loop prepares each batch during the step before
# (prepared_batches). On a CPU the prepare's work competes with the step's for the same cores and
# there are no device waits to hide (CPU box, synthetic_small, batch 2: 787 ms a step against 755)
PREPARE_AHEAD = {"cuda": True, "cpu": False}


def prepared_batches(batches, prepare, device: torch.device):
    """``(item, prepare(item))`` for each item of ``batches`` (for training, scene lists and
    ``TUN3D.prepare``: collated on ``device``, kernel maps built), each prepared on a background
    thread while the caller's step on the one before runs: the host's waits for the device in a
    prepare (the sizes of new voxel sets and pair lists) leave the step's launches going.

    The first batch's step runs before the second prepare starts: it records the plan of kernel
    maps that later prepares build (``TUN3D.prepare``) and loads the kernels the two threads will
    share (their first launches also take turns, ``kernels.runtime``). On CUDA the prepares run on a
    stream of their own, so their waits are for their own work, not for the queued step, and the
    caller's stream waits for a prepare before its batch is handed out. A handed-out batch's
    memory (allocated on the prepare stream, which the caching allocator would give to the next
    prepare as soon as the batch is freed) is held here until the work the caller queued before
    asking for the next batch has finished."""
    stream = torch.cuda.Stream(device) if device.type == "cuda" else None
    in_use = collections.deque()  # (batch, event after the caller's work on it)

    def run(item):
        with torch.cuda.stream(stream) if stream is not None else contextlib.nullcontext():
            batch = prepare(item)
            ready = stream.record_event() if stream is not None else None
        return item, batch, ready

    def handed_out(future):
        item, batch, ready = future.result()
        if ready is not None:
            torch.cuda.current_stream(device).wait_event(ready)
        return item, batch

    def release(batch):
        if stream is None:
            return
        in_use.append((batch, torch.cuda.current_stream(device).record_event()))
        while in_use and in_use[0][1].query():
            in_use.popleft()

    with ThreadPoolExecutor(1, thread_name_prefix="prepare") as pool:
        try:
            futures = (pool.submit(run, item) for item in batches)
            pending, first = next(futures, None), True
            while pending is not None:
                following = None if first else next(futures, None)  # prepared during this step
                item, batch = handed_out(pending)
                yield item, batch
                release(batch)
                if first:  # the first step ran alone
                    following, first = next(futures, None), False
                pending = following
        finally:
            for _, done in in_use:
                done.synchronize()


class StepValues:
    """A training step's loss, gradient norm before clipping and loss terms, kept on the device:
    :meth:`read` brings them to the host in one copy, which waits for the step to finish."""

    def __init__(self, total: torch.Tensor, grad_norm: torch.Tensor, terms: dict):
        self._names = list(terms)
        self._values = torch.stack([t.detach().float() for t in (total, grad_norm, *terms.values())])

    def read(self) -> tuple[float, float, dict]:
        """(loss, gradient norm, {term: value}) as python floats."""
        loss, grad_norm, *terms = self._values.tolist()
        return loss, grad_norm, dict(zip(self._names, terms))


def train_step(net, optimizer, batch, use_amp: bool, clip: float) -> StepValues:
    """One optimizer step on a batch (scene dicts or a ``Batch``, e.g. from
    :func:`prepared_batches`; bf16 autocast when ``use_amp``, gradients clipped to L2 norm
    ``clip``); returns its values unread (:class:`StepValues`): the training loop reads them once
    it has queued the next step, so that the host queues that step while the device finishes this
    one (a read-back stalls the host until the device is idle)."""
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=use_amp):
        losses = net(batch)
    total = losses["loss"]
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    params = [p for group in optimizer.param_groups for p in group["params"]]
    grad_norm = torch.nn.utils.clip_grad_norm_(params, clip)
    optimizer.step()
    return StepValues(total, grad_norm, {k: v for k, v in losses.items() if k != "loss"})


def main(argv=None):
    started = time.time()  # --max-minutes and --fit-minutes count this process from here
    args = parse_args(argv)
    ddp = Dist(args.device)
    limit_host_threads(ddp.device)
    torch.manual_seed(args.seed + ddp.rank)
    out = args.out or os.path.join("runs", args.dataset)
    os.makedirs(out, exist_ok=True)
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            sys.exit(f"error: --set takes KEY=VALUE, got {item!r}")
        try:
            overrides[key] = json.loads(value)  # numbers, lists, true/false
        except json.JSONDecodeError:
            overrides[key] = value  # plain strings such as wall_param=4x3d
    try:
        model = TUN3D.from_config(args.config or RECIPES[args.dataset][0], **overrides).to(ddp.device)
    except (TypeError, ValueError, KeyError) as err:
        sys.exit(f"error: bad model config override {overrides}: {err}")
    if args.init:
        init_weights(model, args.init, args.resume)
    if ddp.main:
        roots = data_roots(args, out)
    if ddp.world > 1:
        dist.barrier()
    roots = data_roots(args, out) if not ddp.main else roots

    loader, sampler, train_sets, val_sets = build_loaders(args, roots, ddp)

    optimizer = build_optimizer(model.parameters(), args.lr, args.weight_decay)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, args.milestones, gamma=0.1)
    start_epoch, step, spent, plan = 0, 0, 0.0, None   # spent: minutes of earlier processes
    last = os.path.join(out, "last.pt")
    if args.resume:
        if not os.path.isfile(last):
            sys.exit(f"error: --resume but {last} does not exist")
        state = torch.load(last, map_location=ddp.device, weights_only=True)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch, step = state["epoch"], state["step"]
        spent, plan = state.get("minutes", 0.0), state.get("plan")
        if args.fit_minutes and plan:
            args.epochs, args.milestones = plan["epochs"], plan["milestones"]
        # the command line (or the --fit-minutes plan) defines the schedule: a resumed run may
        # move its milestones
        set_milestones(optimizer, scheduler, args.milestones)

    net = model
    if ddp.world > 1:
        if ddp.device.type == "cuda":  # torch's SyncBatchNorm runs on GPUs only; on CPU BN stays per rank
            net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        net = torch.nn.parallel.DistributedDataParallel(
            net, device_ids=[ddp.device.index] if ddp.device.type == "cuda" else None,
            find_unused_parameters=True)
    use_amp = ddp.device.type == "cuda" and not args.no_amp
    log = JsonlLog(out, ddp.main)
    if ddp.main:
        n_params = sum(p.numel() for p in model.parameters())
        print(f"training {args.dataset}: {len(loader.dataset)} samples/epoch, {n_params / 1e6:.2f} M "
              f"parameters, {ddp.world} process(es) on {ddp.device}, amp={use_amp}", flush=True)

    stop = False
    epoch = start_epoch
    while epoch < args.epochs:
        epoch_started = time.time()
        set_epoch(loader, sampler, train_sets, epoch)
        net.train()
        sums, count = {}, 0
        prepared = itertools.count(step)  # the step each prepared batch is for
        ahead = PREPARE_AHEAD.get(ddp.device.type, False) and not args.no_prepare_ahead

        def prepare(scenes):
            return exit_on_out_of_memory(lambda: model.prepare(scenes), scenes, next(prepared),
                                         args, ahead)
        batches = (prepared_batches(loader, prepare, ddp.device) if ahead
                   else ((scenes, prepare(scenes)) for scenes in loader))
        bar = tqdm(batches, total=len(loader), desc=f"epoch {epoch + 1}/{args.epochs}",
                   disable=not ddp.main, dynamic_ncols=True, file=sys.stdout)
        step_end = last_read = time.time()
        queued = None  # (step, scenes, StepValues, data_s) of the step before, read after the next

        def report(at, scenes, step_values, data_s):
            """Read back a queued step's values (its loss checked) and log them; ``step_s`` is the
            time since the step before was read: one step's share of the loop."""
            nonlocal count, last_read
            loss, grad_norm, values = step_values.read()
            if not math.isfinite(loss):
                names = ", ".join(s["name"] for s in scenes)
                sys.exit(f"error: non-finite loss {loss} at step {at} (scenes {names})")
            for k, v in values.items():
                sums[k] = sums.get(k, 0.0) + v
            count += 1
            now = time.time()
            step_s, last_read = now - last_read, now
            bar.set_postfix({k.replace("loss_", ""): f"{v:.3f}" for k, v in values.items()}
                            | {"scenes/s": f"{len(scenes) * ddp.world / step_s:.1f}",
                               "data ms": f"{1e3 * data_s:.0f}"})
            log.write({"step": at, "epoch": epoch, "lr": optimizer.param_groups[0]["lr"],
                       "loss": loss, "grad_norm": grad_norm, **values,
                       "data_s": data_s, "step_s": step_s})

        for scenes, batch in bar:
            tick = time.time()
            data_s = tick - step_end  # waiting for the loader and the batch's prepare
            step_values = exit_on_out_of_memory(
                lambda: train_step(net, optimizer, batch, use_amp, args.clip), scenes, step, args,
                ahead)
            step += 1
            if queued is not None:  # the step before, read now that this one is queued
                report(*queued)
            queued = (step, scenes, step_values, data_s)
            step_end = time.time()
            if args.max_steps and step >= args.max_steps:
                stop = True
            minutes = (time.time() - started) / 60
            stop = ddp.any(stop or bool(args.max_minutes and minutes > args.max_minutes)
                           or bool(args.fit_minutes and spent + minutes > args.fit_minutes))
            if stop:
                break
        if queued is not None:
            report(*queued)
        batches.close()  # after a break: the next batch's prepare finishes before validation runs
        completed = count == len(loader)
        if completed:
            scheduler.step()
        epoch_means = ddp.mean({k: v / max(count, 1) for k, v in sums.items()})
        finished_epoch = epoch + 1 if completed else epoch  # a cut epoch is redone on --resume
        record = {"epoch_end": epoch + 1, "step": step, "minutes": (time.time() - started) / 60,
                  **{f"mean_{k}": v for k, v in epoch_means.items()}}
        val_started = time.time()
        if args.val_every and ((epoch + 1) % args.val_every == 0 or epoch + 1 == args.epochs or stop):
            metrics = evaluate_model(model, val_sets, max_scenes=args.val_scenes,
                                     rank=ddp.rank, world=ddp.world, progress=ddp.main)
            record.update(metrics)
        if args.fit_minutes and plan is None and completed and finished_epoch >= 2:
            # this epoch's training plus its validation spread over --val-every epochs
            val_min = (time.time() - val_started) / 60
            epoch_min = (val_started - epoch_started) / 60 + val_min / max(args.val_every, 1)
            timing = ddp.mean({"epoch": epoch_min, "spent": spent + (time.time() - started) / 60})
            args.epochs, args.milestones = fit_schedule(  # the same plan on every rank
                args.fit_minutes, timing["spent"], timing["epoch"], finished_epoch, args.epochs,
                args.milestones)
            plan = {"epochs": args.epochs, "milestones": args.milestones}
            set_milestones(optimizer, scheduler, args.milestones)
            record["plan"] = plan
        if ddp.main:
            save_checkpoint(last, model, optimizer, scheduler, finished_epoch, step,
                            spent + (time.time() - started) / 60, plan)
            model.save(os.path.join(out, "model.safetensors"))
            print(json.dumps(record), flush=True)
        log.write(record)
        if stop:
            break
        epoch += 1
    ddp.close()


if __name__ == "__main__":
    main()
