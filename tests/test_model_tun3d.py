import os
import numpy as np
import pytest
import torch

import tun3d
from tun3d.data.synthetic.generator import generate_scene
from tun3d.model import collate
from tun3d.model.configs import S3DIS_CLASSES, SCANNET_CLASSES
from tun3d.model.heads import quantile_levels

TINY = dict(backbone_planes=(16, 32, 32, 32), backbone_blocks=(1, 1, 1, 1), neck_channels=32)
KEYS = ("name", "points", "boxes", "labels", "walls", "classes")


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def scene():
    s = generate_scene(3, shape="rect", max_points=3000, points_spacing=0.03)
    return {k: s[k] for k in KEYS}


def _tiny(name="synthetic_small", seed=0, **kw):
    torch.manual_seed(seed)
    return tun3d.TUN3D.from_config(name, **{**TINY, **kw})


def test_parameter_names_and_reference_count():
    full = tun3d.TUN3D.from_config("scannet")
    names = dict(full.named_parameters())
    for key in ("backbone.conv1.kernel", "backbone.layer1.0.conv1.kernel",
                "backbone.layer2.0.downsample.0.kernel", "neck.up_block_2.0.kernel",
                "neck.out_block_0.0.kernel", "det_head.conv_cls.weight", "det_head.conv_reg.bias",
                "layout_head.z_fusion.0.weight", "layout_head.conv_blocks.2.conv.weight",
                "layout_head.z_encoder.4.weight", "layout_head.conv_reg.2.weight"):
        assert key in names, key
    # hand count: stem 27*3*64; stages (3,4,6,3) basic blocks of 3x3x3 convs; 1x1 downsamples;
    # BN (2 per channel); neck 2 transposed + 4 convs (+BN); heads.
    k = 27
    conv = lambda a, b: k * a * b
    bn = lambda c: 2 * c
    backbone = conv(3, 64) + bn(64)
    cin = 64
    for n, c in zip((3, 4, 6, 3), (64, 128, 128, 128)):
        backbone += conv(cin, c) + conv(c, c) + 2 * bn(c) + cin * c + bn(c)
        backbone += (n - 1) * (2 * conv(c, c) + 2 * bn(c))
        cin = c
    neck = 6 * (conv(128, 128) + bn(128))
    det = 128 * 6 + 6 + 128 * 18 + 18
    layout = (1 * 128 + 128 + 128 * 128 + 128 + bn(128)) + 3 * (128 * 128 + bn(128)) + 129 \
        + (10 * 32 + 32 + 2 * (32 * 32 + 32) + bn(32)) + (160 * 160 + 160 + 160 * 5 + 5)
    assert sum(p.numel() for p in full.parameters()) == backbone + neck + det + layout


def test_init_matches_reference():
    model = tun3d.TUN3D.from_config("scannet")
    torch.testing.assert_close(model.det_head.conv_cls.bias, torch.full((18,), -4.59512), atol=1e-4, rtol=0)
    assert abs(model.det_head.conv_cls.weight.std().item() - 0.01) < 1e-3
    w = model.backbone.layer3[1].conv1.kernel
    assert abs(w.std().item() - (2 / (27 * 128)) ** 0.5) < 2e-3
    bound = torch.tensor(1 / (27 * 128) ** 0.5, dtype=torch.float32).item()  # the fp32 bound uniform_ draws to
    up = model.neck.up_block_2[0].kernel
    assert up.abs().max().item() <= bound and up.abs().max().item() > 0.9 * bound
    np.testing.assert_allclose(quantile_levels(10).numpy(),
                               [0.005] + [i / 9 for i in range(1, 9)] + [0.995], rtol=1e-6)


@pytest.mark.parametrize("n_quantiles", [10, 1])
def test_scene_quantiles_give_torch_quantiles_bits_for_a_whole_batch(device, no_device_waits, n_quantiles):
    # one sort for the batch and host-side ranks: the same bits as torch.quantile scene by scene,
    # for scenes of 1, 2 and many points, with ties, in any scene order; on CUDA no wait for the
    # device
    from tun3d.model.heads import LayoutHead
    head = LayoutHead(16, 7, 0.02, n_quantiles=n_quantiles).to(device)
    gen = torch.Generator().manual_seed(4)
    sizes = [1, 2, 1000, 37, 5000]
    points = [torch.randn(n, 3, generator=gen).to(device) * 2 for n in sizes]
    points[3][:, 2] = points[3][:, 2].round()  # ties
    for batch in (points, points[2:3], points[::-1]):
        with no_device_waits():
            got = head.scene_quantiles(batch)
        want = torch.stack([torch.quantile(p[:, 2].float(), head.quantile_levels) for p in batch])
        assert got.shape == (len(batch), n_quantiles) and torch.equal(got, want)
    with pytest.raises(ValueError, match="points in every scene"):
        head.scene_quantiles([points[0], points[0][:0]])


def test_forward_backward_reaches_every_parameter(scene, device):
    model = _tiny().to(device)
    out = model([scene])
    assert set(out) == {"cls_bbox_loss", "bbox_loss", "cls_layout_loss", "layout_loss", "loss"}
    assert all(torch.isfinite(v) for v in out.values())
    assert out["bbox_loss"] > 0 and out["layout_loss"] > 0
    out["loss"].backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, missing


def test_training_on_the_gather_layout_matches_the_pair_path(scene, device, monkeypatch):
    # CUDA trains on the gather layout (fp32 from fill 0.5, 16-bit from 0.3) with the Warp row
    # gather and one gather of the output gradient for both gradients; forced here for every conv
    # it takes (several blocks each), the loss and every gradient match the pair path's
    import kernels.sparse.functional as spf
    model = _tiny().to(device)
    runs = []
    for fill, warp in ((None, ()), (0.0, ("gather",))):
        monkeypatch.setitem(spf.GATHER_MIN_FILL, device.type, (fill, fill, None))
        monkeypatch.setitem(spf.WARP_GATHER_LAYOUTS, device.type, warp)
        monkeypatch.setitem(spf._GATHER_BLOCK_ELEMENTS, device.type, 4096)
        monkeypatch.setitem(spf.PADDED_MAX_ELEMENTS, device.type, (0, 0))
        model.zero_grad(set_to_none=True)
        torch.manual_seed(1)
        loss = model([scene])["loss"]
        loss.backward()
        runs.append((loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters()}))
    (loss_pairs, grads_pairs), (loss_gather, grads_gather) = runs
    torch.testing.assert_close(loss_gather, loss_pairs, rtol=1e-5, atol=0)
    for name, grad in grads_pairs.items():
        torch.testing.assert_close(grads_gather[name], grad, rtol=1e-4, atol=1e-6, msg=name)


def _per_scene_losses(model, batch):
    """Slow reference of ``TUN3D.forward``: every scene assigned and reduced alone, then the
    batch normalisation by the total positive counts."""
    from tun3d.model.assign import assign_nearest
    from tun3d.model.boxes import decode_boxes
    from tun3d.model.losses import diou_loss, sigmoid_focal_loss, wall_l1_loss
    det, (wall_loc, wall_batch, wall_cls, wall_reg), _ = model._run(batch)
    sums = dict(cls_bbox=0.0, bbox=0.0, cls_layout=0.0, layout=0.0, det_pos=0, layout_pos=0)
    for b, sc in enumerate(batch.scenes):
        spec = model.config.dataset_of(sc)
        det_w, layout_w = spec.det_weight * spec.dataset_weight, spec.layout_weight * spec.dataset_weight
        loc, reg, cls = model._scene_det(det, b, len(batch.scenes), spec.name)
        lvl = torch.cat([torch.full((int((scene == b).sum()),), level) for level, (_, scene, _, _)
                         in enumerate(det)])
        boxes, labels = batch.boxes[b], batch.labels[b]
        box_level = torch.tensor(spec.label2level)[labels]
        out = assign_nearest(loc, boxes[:, :3], model.config.center_k, lvl[:, None] == box_level[None, :])
        pos = out >= 0
        target = torch.cat([labels, torch.tensor([cls.shape[1]])])[out]
        sums["cls_bbox"] += det_w * sigmoid_focal_loss(cls, target).sum()
        sums["bbox"] += det_w * diou_loss(decode_boxes(loc[pos], reg[pos]), boxes[out[pos]]).sum()
        sums["det_pos"] += int(pos.sum())
        m = wall_batch == b
        centres = batch.walls[b].mean(1)[:, :wall_loc.shape[1]]
        w_out = assign_nearest(wall_loc[m], centres, model.config.layout_k)
        w_pos = w_out >= 0
        if w_pos.any():
            sums["cls_layout"] += layout_w * sigmoid_focal_loss(wall_cls[m], (~w_pos).long()).sum()
        target = model.wall_param.encode(batch.walls[b][w_out[w_pos]], wall_loc[m][w_pos])
        sums["layout"] += layout_w * wall_l1_loss(model.wall_param.activate(wall_reg[m][w_pos]), target).sum()
        sums["layout_pos"] += int(w_pos.sum())
    return {"cls_bbox_loss": sums["cls_bbox"] / max(sums["det_pos"], 1),
            "bbox_loss": sums["bbox"] / sums["det_pos"],
            "cls_layout_loss": sums["cls_layout"] / max(sums["layout_pos"], 1),
            "layout_loss": sums["layout"] / sums["layout_pos"]}


def test_batched_losses_equal_per_scene_reference():
    """Three scenes of two datasets (different class columns and weights), one without walls:
    the batched assignment and reduction give the per-scene losses."""
    model = _tiny("scannet_s3dis")
    scenes = []
    for seed, dataset, shape in ((3, "scannet", "L"), (4, "s3dis", "rect"), (5, "scannet", "rect")):
        s = {k: v for k, v in generate_scene(seed, shape=shape, max_points=3000, points_spacing=0.03).items()
             if k in KEYS}
        s["dataset"] = dataset
        if dataset == "s3dis":
            s["labels"] = s["labels"] % len(S3DIS_CLASSES)
        scenes.append(s)
    scenes[2]["walls"] = np.zeros((0, 4, 3), np.float32)
    batch = collate(scenes, model.config.voxel_size, reduce="first")
    got = model(batch)
    want = _per_scene_losses(model, batch)
    assert got["bbox_loss"] > 0 and got["layout_loss"] > 0
    for key, value in want.items():
        torch.testing.assert_close(got[key], value.float(), rtol=1e-5, atol=1e-6, msg=key)
    # the background's masked terms give no gradient: the gradients of the positives' terms alone
    grads = [torch.autograd.grad(sum(losses[k] for k in want), model.parameters(), allow_unused=True)
             for losses in (got, _per_scene_losses(model, batch))]
    assert sum(g is not None for g in grads[0]) > 20
    for name, a, b in zip(dict(model.named_parameters()), *grads):
        if a is None or b is None:
            assert a is None and b is None, name
            continue
        torch.testing.assert_close(a, b.float(), rtol=1e-4, atol=1e-7, msg=name)


def test_first_rows_are_a_boolean_selection_of_fixed_length():
    """The True rows in order, then fill rows (0) marked not real; the length is the capacity, cut
    at the number of rows (also for none)."""
    from tun3d.model.tun3d import _first_rows
    gen = torch.Generator().manual_seed(0)
    for n, capacity in ((50, 40), (50, 500), (7, 7), (0, 5)):
        keep = torch.rand(n, generator=gen) < 0.3
        rows, real = _first_rows(keep, capacity)
        assert len(rows) == len(real) == min(capacity, n)
        count = int(keep.sum())
        assert rows[real].tolist() == keep.nonzero().squeeze(1).tolist() and int(real.sum()) == count
        assert (rows[~real] == 0).all()


@pytest.mark.parametrize("wall_param", ["bev", "2x3d_height", "4x3d", "pq"])
def test_background_regression_outputs_reach_neither_losses_nor_gradients(scene, wall_param,
                                                                          monkeypatch):
    """The positives' regression terms are gathered into lists of fixed length whose fill rows
    (row 0, against a stand-in target: a unit box, an all-zero wall quad whose "pq" normal is
    undefined) are masked out: raw box and wall outputs of 1e4 at the background rows (exp()
    overflows there) leave the losses and every gradient bit for bit as they were."""
    import tun3d.model.tun3d as module
    model = _tiny(wall_param=wall_param)
    assigned = {}
    for name in ("assign_boxes", "assign_walls"):
        def capture(*args, real=getattr(module, name), name=name, **kwargs):
            assigned[name] = real(*args, **kwargs)
            return assigned[name]
        monkeypatch.setattr(module, name, capture)
    run = model._run

    def background_outputs_large(batch):
        det, (wall_loc, wall_batch, wall_cls, wall_reg), levels = run(batch)
        box_bg = (assigned["assign_boxes"] < 0).split([len(level[2]) for level in det])
        det = [(loc, b, reg + 1e4 * bg[:, None], cls) for (loc, b, reg, cls), bg in zip(det, box_bg)]
        wall_reg = wall_reg + 1e4 * (assigned["assign_walls"] < 0)[:, None]
        return det, (wall_loc, wall_batch, wall_cls, wall_reg), levels

    batch = collate([scene], model.config.voxel_size)
    results = []
    for large in (False, True):
        if large:
            monkeypatch.setattr(model, "_run", background_outputs_large)
        model.zero_grad(set_to_none=True)
        losses = model(batch)
        losses["loss"].backward()
        results.append((losses, [p.grad for p in model.parameters()]))
    (clean, clean_grads), (large, large_grads) = results
    assert (assigned["assign_boxes"] < 0).any() and (assigned["assign_walls"] < 0).any()
    assert all(torch.isfinite(v) and torch.equal(v, large[k]) for k, v in clean.items())
    assert all(torch.equal(a, b) for a, b in zip(clean_grads, large_grads) if a is not None)


def test_scene_without_objects_or_walls(scene):
    model = _tiny()
    empty = dict(scene, boxes=np.zeros((0, 6), np.float32), labels=np.zeros(0, np.int64),
                 walls=np.zeros((0, 4, 3), np.float32))
    out = model([empty])
    assert out["bbox_loss"].item() == 0 and out["layout_loss"].item() == 0
    assert out["cls_layout_loss"].item() == 0 and out["cls_bbox_loss"].item() > 0
    out["loss"].backward()
    with pytest.raises(ValueError, match="labels outside"):
        model([dict(scene, labels=scene["labels"] + 100)])


def test_layout_weight_per_dataset(scene):
    """Same input, datasets with layout weight 0.25 (scannet) and 0.2 (s3dis): layout losses scale."""
    model = _tiny("scannet_s3dis")
    batch = collate([dict(scene, dataset="scannet"), dict(scene, dataset="s3dis", labels=scene["labels"] * 0)],
                    model.config.voxel_size, reduce="first")
    both = model(batch)
    one = {d: model(collate([dict(scene, dataset=d, labels=scene["labels"] * 0)], model.config.voxel_size))
           for d in ("scannet", "s3dis")}
    # a batch of two identical scenes has the same BN statistics as one scene
    torch.testing.assert_close(one["s3dis"]["layout_loss"] / one["scannet"]["layout_loss"],
                               torch.tensor(0.2 / 0.25))
    torch.testing.assert_close(both["layout_loss"], (one["s3dis"]["layout_loss"]
                                                     + one["scannet"]["layout_loss"]) / 2)


def test_class_slicing_in_predict(scene):
    model = _tiny("scannet_s3dis")
    union = model.config.classes
    with torch.no_grad():
        model.det_head.conv_cls.weight.zero_()
        model.det_head.conv_cls.bias.fill_(-20.0)
        model.det_head.conv_cls.bias[union.index("table")] = 20.0
    for dataset, classes in (("scannet", SCANNET_CLASSES), ("s3dis", S3DIS_CLASSES)):
        p = model.predict(scene["points"], dataset=dataset)
        assert p["class_names"] == classes and len(p["labels"]) > 0
        assert set(p["labels"].tolist()) == {classes.index("table")}
    with torch.no_grad():
        model.det_head.conv_cls.bias[union.index("table")] = -20.0
        model.det_head.conv_cls.bias[union.index("bookshelf")] = 20.0  # ScanNet-only class
    assert len(model.predict(scene["points"], dataset="s3dis")["labels"]) == 0
    assert len(model.predict(scene["points"], dataset="scannet")["labels"]) > 0


def test_save_load_round_trip(tmp_path, scene):
    model = _tiny(wall_param="bev")
    model([scene])  # train-mode pass: BN running stats move away from init
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    path = tmp_path / "m.safetensors"
    model.save(path)
    from safetensors import safe_open
    with safe_open(str(path), framework="pt") as f:
        assert "config" in f.metadata()
    loaded = tun3d.TUN3D.from_checkpoint(path)
    assert loaded.config == model.config
    ref, new = model.state_dict(), loaded.state_dict()
    assert ref.keys() == new.keys()
    for k in ref:
        torch.testing.assert_close(new[k], ref[k], rtol=0, atol=0)
    a, b = model.predict(scene["points"]), loaded.predict(scene["points"])
    for k in ("boxes", "scores", "labels", "walls", "wall_scores"):
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    bad = tmp_path / "bad.safetensors"
    from safetensors.torch import save_file
    save_file({"x": torch.zeros(1)}, str(bad))
    with pytest.raises(ValueError, match="not a TUN3D checkpoint"):
        tun3d.TUN3D.from_checkpoint(bad)


def test_predict_inputs(scene, device, request):
    if device.type == "cuda":  # CUDA index_add_ is atomic: make the two runs bit-comparable
        torch.use_deterministic_algorithms(True, warn_only=True)
        request.addfinalizer(lambda: torch.use_deterministic_algorithms(False))
    model = _tiny().to(device)
    pts = scene["points"].copy()
    # colours whose 0-1 form scales back to the same float32 exactly, so both inputs are equal
    scaled = pts.copy()
    scaled[:, 3:] /= 255.0
    exact = (scaled[:, 3:] * np.float32(255.0)) == pts[:, 3:]
    pts[:, 3:] = np.where(exact, pts[:, 3:], 0.0)
    scaled[:, 3:] = np.where(exact, scaled[:, 3:], 0.0)
    a = model.predict(pts)
    b = model.predict(torch.from_numpy(scaled).to(device))
    for k in ("boxes", "scores", "labels", "walls", "wall_scores"):
        torch.testing.assert_close(a[k], b[k])
    assert a["boxes"].dtype == torch.float32 and a["labels"].dtype == torch.int64
    assert a["walls"].shape[1:] == (4, 3) and a["class_names"] == SCANNET_CLASSES
    assert bool((a["scores"][:-1] >= a["scores"][1:]).all())
    assert model.training  # predict restores the mode
    # an eval model with one submodule left in training mode still predicts in eval mode: its
    # BatchNorm statistics stay as they are and the predictions are the eval model's
    model.eval()
    model.backbone.train()
    stats = [t.clone() for t in model.backbone.state_dict().values()]
    c = model.predict(pts)
    assert all(torch.equal(t, u) for t, u in zip(stats, model.backbone.state_dict().values()))
    for k in ("boxes", "scores", "labels", "walls", "wall_scores"):
        torch.testing.assert_close(c[k], model.predict(pts)[k])
    model.train()
    with pytest.raises(ValueError, match=r"\[N,6\]"):
        model.predict(pts[:, :3])
    with pytest.raises(ValueError, match="empty"):
        model.predict(pts[:0])
    for row, col, bad in ((0, 0, np.nan), (len(pts) - 1, 4, np.inf), (3, 2, -np.inf), (5, 5, np.nan)):
        broken = pts.copy()
        broken[row, col] = bad
        with pytest.raises(ValueError, match="NaN or infinite"):
            model.predict(broken)
    with pytest.raises(KeyError):
        model.predict(pts, dataset="nope")


def test_collate_orients_walls_and_accepts_data_collate(scene):
    from tun3d.data.dataset import collate as data_collate
    flipped = dict(scene, walls=scene["walls"][:, [1, 0, 3, 2]])  # wrong handedness
    mine = collate([flipped], 0.02)
    torch.testing.assert_close(mine.walls[0], torch.from_numpy(scene["walls"]))
    via_data = collate(data_collate([scene, scene]), 0.02)
    assert len(via_data) == 2 and via_data.boxes[1].shape == (len(scene["boxes"]), 6)
    torch.testing.assert_close(via_data.coords[via_data.coords[:, 0] == 0][:, 1:],
                               mine.coords[:, 1:])


def test_collate_copies_host_arrays_to_the_device_without_waiting(scene, device, no_device_waits):
    # the host arrays reach the device through a pinned buffer and asynchronous copies (no wait
    # for the GPU), equal to the scene's own arrays; device points are taken as they are
    from tun3d.model.batch import to_device
    parts = [torch.from_numpy(scene["points"]).double(), torch.from_numpy(scene["points"][:7])]
    with no_device_waits():
        out = to_device(parts, torch.float32, device)
        one = to_device(parts[1:], torch.float32, device)
    assert torch.equal(one.cpu(), parts[1].float()) and one.data_ptr() != parts[1].data_ptr()
    assert out.dtype == torch.float32 and out.device.type == device.type
    assert torch.equal(out.cpu(), torch.cat(parts).float())
    on_device = to_device([out[:5], parts[1]], torch.float32, device)
    assert torch.equal(on_device.cpu(), torch.cat([out[:5].cpu(), parts[1].float()]))
    batch = collate([scene, scene], 0.02, device=device)
    assert torch.equal(batch.boxes[1].cpu(), torch.from_numpy(scene["boxes"]).float())
    assert torch.equal(batch.labels[0].cpu(), torch.from_numpy(scene["labels"]).long())


@pytest.mark.parametrize("name", ["pq", "4x3d", "2x3d_height"])
def test_3d_wall_parameterizations_train(scene, name):
    model = _tiny(wall_param=name)
    out = model([scene])
    assert torch.isfinite(out["loss"]) and out["layout_loss"] > 0
    out["loss"].backward()
    p = model.predict(scene["points"])
    assert p["walls"].shape[1:] == (4, 3)


def test_autocast(scene, device):
    model = _tiny().to(device)
    dtype = torch.bfloat16 if device.type == "cpu" else torch.float16
    with torch.autocast(device.type, dtype=dtype):
        out = model([scene])
        pred = model.predict(scene["points"])
    assert all(torch.isfinite(v) and v.dtype == torch.float32 for v in out.values())
    out["loss"].backward()
    assert pred["boxes"].dtype == torch.float32 and pred["boxes"].device.type == device.type


# fp16 / bf16 against fp32 with the shipped model: the tolerances of the low-precision promise.
# Precision is checked where it lives, on every confident candidate of the heads (decoded box and
# class scores of each location, decoded quad and score of each wall location, before NMS). The
# final boxes are only checked to be the same objects: two candidates of one object whose fp32
# scores differ by less than the bf16 error swap places in NMS, and the kept box then changes by
# the gap between them (a door of room 1,000,000: scores 0.7917 / 0.7910, boxes IoU 0.70 apart).
# Boxes are compared by their faces in metres, like the walls by their corners: the IoU of a thin
# box (a 4 cm picture) drops to 0.95 when one face moves 1 mm. Measured on 2 held-out rooms with
# the demo model shipped 2026-12-14 (second), CPU, bf16 / fp16: candidate box faces 5.8 / 0.9 mm
# (IoU >= 0.951 / 0.993), score 0.006 / 0.0008, wall corners 25 / 2.4 mm, wall score 0.0066 /
# 0.0010; final walls within 38 / 1.5 mm. The metre tolerances are below one ulp of a 4-8 m
# coordinate (bf16 31 mm, fp16 3.9 mm) for boxes and about one ulp for wall corners.
LOW_PRECISION_TOLERANCE = {  # box face (m), score, wall corner (m), wall score
    torch.bfloat16: (0.02, 0.02, 0.04, 0.01),
    torch.float16: (0.003, 0.005, 0.01, 0.002),
}


def _box_faces(boxes):
    """[N, 6] centre + size boxes -> [N, 6] min and max faces (m)."""
    return torch.cat([boxes[:, :3] - boxes[:, 3:6] / 2, boxes[:, :3] + boxes[:, 3:6] / 2], 1)


def _head_candidates(model, batch):
    """Scene 0's decoded head outputs: boxes [N,6], class scores [N,C], wall quads [M,4,3] and
    wall scores [M], all float32."""
    from tun3d.model.boxes import decode_boxes
    with torch.no_grad():
        det, (wall_loc, _, wall_cls, wall_reg), _ = model._run(batch)
    loc, reg, cls = model._scene_det(det, 0, len(batch.scenes), model.config.datasets[0].name)
    return (decode_boxes(loc.float(), reg.float()), cls.float().sigmoid(),
            model.wall_param.decode_raw(wall_reg.float(), wall_loc.float()), wall_cls.float().sigmoid()[:, 0])


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["fp16", "bf16"])
def test_low_precision_predictions_match_fp32(device, dtype):
    from kernels.nms import box_iou
    from tun3d.predict import DEMO_CHECKPOINT
    if not os.path.isfile(DEMO_CHECKPOINT):
        pytest.skip("tun3d/weights/synthetic_demo.safetensors is not present")
    model = tun3d.TUN3D.from_checkpoint(DEMO_CHECKPOINT, map_location=device).eval()
    face_tol, score_tol, corner_tol, wall_score_tol = LOW_PRECISION_TOLERANCE[dtype]
    for seed in (1_000_000, 1_000_001):  # held-out rooms
        points = torch.as_tensor(generate_scene(seed, max_points=40000)["points"], device=device)
        batch = model._batch([{"points": points, "dataset": model.config.datasets[0].name}])
        boxes, scores, quads, wall_scores = _head_candidates(model, batch)
        with torch.autocast(device.type, dtype=dtype):
            low_boxes, low_scores, low_quads, low_wall_scores = _head_candidates(model, batch)
        # every candidate: scores within tolerance; confident ones: boxes and quads too
        assert (scores - low_scores).abs().max() <= score_tol
        assert (wall_scores - low_wall_scores).abs().max() <= wall_score_tol
        conf = scores.max(1).values > 0.5
        assert conf.sum() >= 20
        assert (_box_faces(boxes[conf]) - _box_faces(low_boxes[conf])).abs().max() <= face_tol
        conf = wall_scores > 0.5
        assert conf.sum() >= 10
        assert (quads[conf] - low_quads[conf]).abs().max() <= corner_tol

        with torch.no_grad():
            ref = model.predict(points)
            with torch.autocast(device.type, dtype=dtype):
                low = model.predict(points)
        # every confident fp32 box is found in low precision too: same label, same object
        keep = ref["scores"] > 0.5 + score_tol
        assert keep.sum() >= 10
        iou = box_iou(ref["boxes"][keep], low["boxes"]) * (ref["labels"][keep, None] == low["labels"][None])
        assert iou.max(1).values.min() >= 0.5
        # the same walls, each within the corner tolerance of its nearest low-precision wall
        assert low["walls"].shape == ref["walls"].shape and len(ref["walls"]) >= 4
        dist = (ref["walls"][:, None] - low["walls"][None]).abs().flatten(2).amax(-1)
        gap, nearest = dist.min(1)
        assert gap.max() <= corner_tol and nearest.unique().numel() == len(nearest)
        assert (ref["wall_scores"] - low["wall_scores"][nearest]).abs().max() <= wall_score_tol


def test_folded_batchnorm_matches_unfolded(device, monkeypatch):
    """The shipped model's head outputs with inference BatchNorm folding (kernels.sparse.conv_norm)
    equal those with BN run apart, to rounding: measured on CPU at most 9.5e-7 m for box faces and
    wall corners (one ulp of an 8 m coordinate) and 3.9e-7 for scores; bound 1e-5 for both."""
    import kernels.sparse.modules as sparse_modules
    from tun3d.predict import DEMO_CHECKPOINT
    if not os.path.isfile(DEMO_CHECKPOINT):
        pytest.skip("tun3d/weights/synthetic_demo.safetensors is not present")
    model = tun3d.TUN3D.from_checkpoint(DEMO_CHECKPOINT, map_location=device).eval()
    points = torch.as_tensor(generate_scene(1_000_000, max_points=40000)["points"], device=device)
    batch = model._batch([{"points": points, "dataset": model.config.datasets[0].name}])
    folded = _head_candidates(model, batch)
    monkeypatch.setattr(sparse_modules, "FOLD_BATCHNORM", False)
    apart = _head_candidates(model, batch)
    assert (_box_faces(folded[0]) - _box_faces(apart[0])).abs().max() <= 1e-5
    assert (folded[1] - apart[1]).abs().max() <= 1e-5
    assert (folded[2] - apart[2]).abs().max() <= 1e-5
    assert (folded[3] - apart[3]).abs().max() <= 1e-5


def test_predict_batch_equals_scene_by_scene(device):
    """A batch of two scenes predicts what each scene predicts alone (the single-scene batch skips
    the per-scene row selection)."""
    from tun3d.predict import DEMO_CHECKPOINT
    if not os.path.isfile(DEMO_CHECKPOINT):
        pytest.skip("tun3d/weights/synthetic_demo.safetensors is not present")
    model = tun3d.TUN3D.from_checkpoint(DEMO_CHECKPOINT, map_location=device).eval()
    scenes = [{"name": f"s{seed}", "points": torch.as_tensor(
        generate_scene(seed, max_points=20000)["points"], device=device)} for seed in (11, 12)]
    together = model.predict_batch(scenes)
    for scene, batched in zip(scenes, together):
        alone = model.predict_batch([scene])[0]
        assert len(alone["boxes"]) > 0 and len(alone["walls"]) > 0
        if device.type == "cpu":
            assert torch.equal(batched["labels"], alone["labels"])
            for key in ("boxes", "scores", "walls", "wall_scores"):
                torch.testing.assert_close(batched[key], alone[key], rtol=1e-4, atol=1e-4)
        else:  # the batch's GEMMs have other shapes and round differently: on an H200 two
            # detections whose scores tied to 1.5e-8 swapped places; the same set, in any order
            _assert_same_up_to_order(batched["boxes"], batched["scores"], batched["labels"],
                                     alone["boxes"], alone["scores"], alone["labels"])
            _assert_same_up_to_order(batched["walls"].flatten(1), batched["wall_scores"], None,
                                     alone["walls"].flatten(1), alone["wall_scores"], None)


def _assert_same_up_to_order(items, scores, labels, ref_items, ref_scores, ref_labels, tol=1e-4):
    """Each of ``ref_items`` [N, D] (with its score and label, if any) has its own match among
    ``items``: same label, every value and the score within ``tol``."""
    assert items.shape == ref_items.shape
    gap = (ref_items[:, None] - items[None]).abs().amax(-1)                       # [N, N]
    gap = torch.maximum(gap, (ref_scores[:, None] - scores[None]).abs())
    if labels is not None:
        gap = gap.masked_fill(ref_labels[:, None] != labels[None], torch.inf)
    best, match = gap.min(1)
    assert best.max() <= tol and match.unique().numel() == len(match)


def test_predict_builds_coordinate_structures_from_last_forward(scene, monkeypatch):
    """The second predict builds the whole coordinate plan of the first before its convs, and
    predicts exactly what a model without a plan predicts; training keeps a plan of its own
    (what its convs derive from the maps differs), which the second training step replays."""
    from kernels.sparse.tensor import CoordinateManager
    built = []
    build_plan = CoordinateManager.build_plan
    monkeypatch.setattr(CoordinateManager, "build_plan",
                        lambda self, plan, *args: built.append((build_plan(self, plan, *args), len(plan))))
    model = _tiny().eval()
    other = generate_scene(5, shape="rect", max_points=3000, points_spacing=0.03)
    model.predict(other["points"])
    planned = model.predict(scene["points"])
    assert built[0] == (0, 0) and built[1][0] == built[1][1] > 20
    fresh = _tiny().eval().predict(scene["points"])
    assert len(planned["boxes"]) > 0
    for key in ("boxes", "scores", "labels", "walls", "wall_scores"):
        assert torch.equal(planned[key], fresh[key]), key
    # training forwards too: the loss and its gradients with the plan equal a fresh model's
    batch = collate([scene], model.config.voxel_size, model.config.color_mean)
    model.train()(collate([other], model.config.voxel_size, model.config.color_mean))
    assert built[-1] == (0, 0)  # no training plan yet: the predicts' is not replayed
    grads = []
    for m in (model, _tiny().train()):
        m(batch)["loss"].backward()
        grads.append([p.grad for p in m.parameters()])
    assert built[-2][0] == built[-2][1] > 20 and built[-1] == (0, 0)  # planned, then fresh
    assert all(torch.equal(a, b) for a, b in zip(*grads))


def test_the_network_on_a_prepared_batch_waits_for_nothing(scene, device, no_device_waits):
    """Once a training step has recorded the plan, the network's forward and backward (backbone,
    neck, detection head; fp16 on CUDA) on a prepared batch neither wait for the device nor
    derive a layout from the maps: ``prepare`` derived them."""
    model = _tiny().to(device).train()

    def step(batch):
        with torch.autocast(device.type, torch.float16, enabled=device.type == "cuda"):
            levels = model.neck(model.backbone(model._network_input(batch)))
            loss = sum((t.float() ** 2).mean() for level in levels for t in model.det_head(level))
        loss.backward()

    step(model.prepare([scene]))  # records the training plan
    batch = model.prepare([scene])
    manager = batch.network_input.manager
    planned = len(manager.plan)
    assert any(name[0] == "derive" for name, _ in manager.plan)
    with no_device_waits():
        step(batch)
    assert len(manager.plan) == planned


def test_a_training_step_on_a_prepared_batch_waits_for_nothing(scene, device, no_device_waits):
    """The TUN3D losses' step on a prepared batch (network, assignment, losses, their reduction,
    backward; fp16 on CUDA) never waits for the device: the positives are masked, not selected,
    and the normalisers stay on the device (the training loop reads a step's values once, after
    queueing the next)."""
    model = _tiny().to(device).train()

    def step(batch):
        with torch.autocast(device.type, torch.float16, enabled=device.type == "cuda"):
            losses = model(batch)
        losses["loss"].backward()
        return losses

    step(model.prepare([scene]))  # records the training plan
    batch = model.prepare([scene, scene])
    with no_device_waits():
        losses = step(batch)
    assert losses["bbox_loss"] > 0 and losses["layout_loss"] > 0


def test_a_batch_without_label_bounds_checks_its_labels_on_the_device(scene):
    """A ``Batch`` made without ``collate`` (no host label bounds) still has its labels checked."""
    import dataclasses
    model = _tiny()
    batch = collate([dict(scene, labels=scene["labels"] + 100)], model.config.voxel_size)
    assert batch.label_bounds[0][0] >= 100
    with pytest.raises(ValueError, match="labels outside"):
        model(dataclasses.replace(batch, label_bounds=None))


def test_a_prepared_batch_trains_as_its_scenes(scene):
    """``prepare`` collates and builds the kernel maps once, and the layouts the convs of the
    last training step derived from them; the step on the prepared batch builds and derives
    none and gives the bits (losses and gradients) of a step on the scenes."""
    other = {k: v for k, v in generate_scene(5, shape="rect", max_points=3000,
                                              points_spacing=0.03).items() if k in KEYS}
    model = _tiny().train()
    model([other])["loss"].backward()  # a plan to build from
    torch.manual_seed(1)
    batch = model.prepare([scene, other])
    manager = batch.network_input.manager
    built, planned = manager.misses, len(manager.plan)
    assert built > 20 and model.prepare(batch) is batch and manager.misses == built
    assert any(name[0] == "derive" for name, _ in manager.plan)
    results = []
    for inputs in (batch, [scene, other]):
        model.zero_grad(set_to_none=True)
        torch.manual_seed(1)  # the same random voxel colours for the scenes' own collate
        loss = model(inputs)["loss"]
        loss.backward()
        results.append((loss.detach(), [p.grad.clone() for p in model.parameters()]))
    assert manager.misses == built  # the prepared forward found every structure built
    assert len(manager.plan) == planned  # and every layout derived
    assert torch.equal(results[0][0], results[1][0])
    assert all(torch.equal(a, b) for a, b in zip(results[0][1], results[1][1]))
