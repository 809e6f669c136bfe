"""End-to-end tests of ``python -m tun3d.predict`` (in-process through ``main``) on point-cloud files,
posed RGB-D folders and the demo room with a small random model: every output file is reloaded and
checked against the model's own prediction; bad inputs exit with a message; the unit and floor
checks are compared with hand-made clouds."""
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from tun3d import predict
from tun3d.data.synthetic import SCANNET18, SCANNET_K, generate_scene, render_frames, trajectory, write_posed_images
from tun3d.io.export import from_json
from tun3d.io.spatiallm import parse_layout
from tun3d.model import TUN3D

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def scene():
    return generate_scene(3, max_points=20000)


def _predict(tiny_model_path, out, *args, min_score="0"):
    predict.main([*args, "--checkpoint", tiny_model_path, "--out", str(out), "--device", "cpu",
                  "--min-score", min_score])


def _read_ply(path):
    pc = trimesh.load(path, process=False)
    return np.concatenate([np.asarray(pc.vertices), np.asarray(pc.colors)[:, :3]], 1)


def _check_outputs(out, name, cloud, tiny_model_path=None):
    """All five files of scene `name` agree with each other, the PLY with `cloud` (the cloud the
    model should have seen) and, given `tiny_model_path`, the JSON with model.predict(cloud)."""
    paths = predict.output_paths(str(out), name)
    assert all(os.path.isfile(p) for p in paths)
    json_path, txt_path, glb_path, ply_path, bev_path = paths
    pred = from_json(json_path)
    assert len(pred["boxes"]) and len(pred["walls"])        # every writer sees boxes and walls
    if tiny_model_path is not None:
        direct = TUN3D.from_checkpoint(tiny_model_path).predict(cloud)
        np.testing.assert_allclose(pred["boxes"], direct["boxes"].numpy(), atol=1e-6)
        np.testing.assert_array_equal(pred["labels"], direct["labels"].numpy())
        np.testing.assert_allclose(pred["scores"], direct["scores"].numpy(), atol=1e-6)
        np.testing.assert_allclose(pred["walls"], direct["walls"].numpy().reshape(-1, 4, 3), atol=1e-6)

    layout = parse_layout(open(txt_path).read())
    assert layout["n_skipped"] == 0
    np.testing.assert_allclose(layout["boxes"], pred["boxes"], atol=1e-4)  # 4 decimals in the text
    assert layout["box_classes"] == pred["class_names_of_boxes"]
    np.testing.assert_allclose(layout["walls"], pred["walls"], atol=2e-4)

    glb = trimesh.load(glb_path, force="scene")
    assert isinstance(glb.geometry["points"], trimesh.PointCloud)
    assert len(glb.geometry["points"].vertices) == len(cloud)
    names = list(glb.geometry)
    assert sum(n.startswith("box_") for n in names) == len(pred["boxes"])
    assert sum(n.startswith("wall_") for n in names) == len(pred["walls"])
    for i, label in enumerate(pred["class_names_of_boxes"][:5]):
        assert f"box_{i}_{label}" in names and isinstance(glb.geometry[f"box_{i}_{label}"], trimesh.Trimesh)

    used = _read_ply(ply_path)
    np.testing.assert_allclose(used[:, :3], cloud[:, :3], atol=1e-6)
    np.testing.assert_array_equal(used[:, 3:], np.clip(np.rint(cloud[:, 3:]), 0, 255))

    bev = cv2.imread(bev_path)
    assert bev is not None and bev.shape == (800, 800, 3) and bev.std() > 0
    return pred


def test_ply_point_cloud_end_to_end(tiny_model_path, scene, tmp_path, capsys):
    path = tmp_path / "room.ply"
    colors = np.hstack([scene["points"][:, 3:].astype(np.uint8), np.full((len(scene["points"]), 1), 255, np.uint8)])
    trimesh.PointCloud(scene["points"][:, :3], colors=colors).export(path)
    _predict(tiny_model_path, tmp_path / "out", str(path))
    out = capsys.readouterr().out
    assert "room:" in out and "wrote" in out and "assumed" not in out
    cloud = np.c_[scene["points"][:, :3], colors[:, :3]].astype(np.float32)  # PLY colours are uint8
    pred = _check_outputs(tmp_path / "out", "room", cloud, tiny_model_path)
    assert set(pred["class_names_of_boxes"]) <= set(SCANNET18)


def test_min_score_filters_the_outputs(tiny_model_path, scene, tmp_path):
    path = str(tmp_path / "scan.npy")
    np.save(path, scene["points"][::4])
    direct = TUN3D.from_checkpoint(tiny_model_path).predict(scene["points"][::4])
    threshold = float(direct["scores"].median())
    _predict(tiny_model_path, tmp_path / "out", path, min_score=str(threshold))
    pred = from_json(predict.output_paths(str(tmp_path / "out"), "scan")[0])
    assert len(pred["boxes"]) == int((direct["scores"] >= threshold).sum()) < len(direct["scores"])
    assert (pred["scores"] >= threshold).all()
    assert len(pred["walls"]) == len(direct["walls"])  # walls have their own threshold in the model


@pytest.mark.parametrize("ext", [".bin", ".npy", ".txt"])
def test_array_point_cloud_formats(tiny_model_path, scene, tmp_path, ext):
    cloud = scene["points"][::4].copy()                     # 5000 points: quick
    path = str(tmp_path / f"scan{ext}")
    if ext == ".bin":
        cloud.astype(np.float32).tofile(path)
    elif ext == ".npy":
        cloud = np.concatenate([cloud[:, :3], np.full((len(cloud), 3), 128, np.float32)], 1)
        np.save(path, cloud[:, :3])                         # xyz only: grey 128 colours
    else:
        np.savetxt(path, cloud, fmt="%.9g")
    _predict(tiny_model_path, tmp_path / "out", path)
    _check_outputs(tmp_path / "out", "scan", cloud)


def test_posed_rgbd_folder_is_fused(tiny_model_path, scene, tmp_path, capsys):
    K = SCANNET_K.copy()
    K[:2] /= 4
    K[:2, 2] = (SCANNET_K[:2, 2] + 0.5) / 4 - 0.5              # 160 x 120 frames
    poses = trajectory(scene, 4, seed=0)
    frames = render_frames(scene, poses, K=K, size=(160, 120))
    folder = tmp_path / "scene0007_00"
    write_posed_images(str(folder), frames["color"], frames["depth"], poses, K=K)
    _predict(tiny_model_path, tmp_path / "out", str(folder))
    assert "TSDF fusion" in capsys.readouterr().out
    fused = _read_ply(tmp_path / "out" / "scene0007_00.ply")
    assert len(fused) > 500
    # the fused surface lies on the room's mesh (floor already at z = 0: no shift applied)
    surface = trimesh.sample.sample_surface(scene["mesh"], 300_000, seed=0)[0]
    dist = cKDTree(surface).query(fused[:, :3])[0]
    assert np.median(dist) < 0.02 and np.quantile(dist, 0.95) < 0.05
    _check_outputs(tmp_path / "out", "scene0007_00", fused)


def test_demo(tiny_model_path, tmp_path, capsys, monkeypatch):
    from tun3d.io import plots
    drawn = {}
    bev_png = plots.bev_png
    monkeypatch.setattr(plots, "bev_png", lambda *a, gt=None, **k: drawn.update(gt=gt) or bev_png(*a, gt=gt, **k))
    from kernels import runtime
    retained = []  # the CPU run keeps freed memory (recorded, not done: this is pytest's process)
    monkeypatch.setattr(runtime, "retain_freed_memory", lambda: retained.append(True) or True)
    _predict(tiny_model_path, tmp_path, "--demo", "--seed", "5")
    assert retained == [True]
    demo = generate_scene(5)
    assert f"demo: generated synthetic room {demo['name']}" in capsys.readouterr().out
    _check_outputs(tmp_path, demo["name"], demo["points"])
    # the BEV shows the room's ground truth under the prediction
    for key in ("boxes", "labels", "walls"):
        np.testing.assert_array_equal(drawn["gt"][key], demo[key])


def test_demo_with_the_shipped_model(tmp_path):
    if not os.path.isfile(predict.DEMO_CHECKPOINT):
        pytest.skip("tun3d/weights/synthetic_demo.safetensors is not present")
    predict.main(["--demo", "--out", str(tmp_path), "--device", "cpu"])
    name = generate_scene(predict.DEMO_SEED, with_points=False)["name"]
    pred = from_json(tmp_path / f"{name}.json")
    assert len(pred["boxes"]) and len(pred["walls"])


def _exit_message(args):
    with pytest.raises(SystemExit) as exc:
        predict.main(args)
    message = str(exc.value.code)
    assert message.startswith("error:")
    return message


def test_bad_inputs_exit_with_a_message(tiny_model_path, tmp_path):
    out = ["--checkpoint", tiny_model_path, "--out", str(tmp_path / "out")]
    assert "does not exist" in _exit_message([str(tmp_path / "missing.ply"), *out])
    (tmp_path / "room.obj").write_text("v 0 0 0\n")
    assert "unknown point-cloud extension '.obj'" in _exit_message([str(tmp_path / "room.obj"), *out])
    np.zeros(7, np.float32).tofile(tmp_path / "odd.bin")
    assert "not a multiple of 6" in _exit_message([str(tmp_path / "odd.bin"), *out])
    np.save(tmp_path / "empty.npy", np.zeros((0, 6), np.float32))
    assert "empty" in _exit_message([str(tmp_path / "empty.npy"), *out])
    (tmp_path / "empty.txt").write_text("")
    assert "empty" in _exit_message([str(tmp_path / "empty.txt"), *out])
    np.full((4, 6), np.nan, np.float32).tofile(tmp_path / "nan.bin")
    assert "empty" in _exit_message([str(tmp_path / "nan.bin"), *out])
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat nonsense\n")
    assert "bad.ply" in _exit_message([str(tmp_path / "bad.ply"), *out])
    np.save(tmp_path / "two.npy", np.zeros((5, 2), np.float32))
    assert "got shape (5, 2)" in _exit_message([str(tmp_path / "two.npy"), *out])
    images = tmp_path / "photos"
    images.mkdir()
    for i in range(2):
        cv2.imwrite(str(images / f"{i}.jpg"), np.full((8, 8, 3), 100, np.uint8))
    assert "--dust3r PATH" in _exit_message([str(images), *out])
    (tmp_path / "walk.mp4").write_bytes(b"\0" * 16)
    assert "--dust3r PATH" in _exit_message([str(tmp_path / "walk.mp4"), *out])
    (tmp_path / "nothing").mkdir()
    assert "no .jpg/.png images" in _exit_message([str(tmp_path / "nothing"), *out])
    assert "not both" in _exit_message([str(tmp_path / "odd.bin"), "--demo", *out])
    assert "give an INPUT" in _exit_message(out)
    assert "--frames must be >= 1" in _exit_message(["--demo", "--frames", "0", *out])
    assert "--scale must be a positive" in _exit_message(["--demo", "--scale", "-1", *out])
    assert "--min-score must be a score between 0 and 1" in _exit_message(["--demo", "--min-score", "2", *out])
    assert "--min-score must be" in _exit_message(["--demo", "--min-score", "nan", *out])
    assert not (tmp_path / "out").exists()


def test_bad_checkpoint_device_and_overwrite(tiny_model_path, scene, tmp_path):
    cloud = tmp_path / "room.npy"
    np.save(cloud, scene["points"][:100])
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"x" * 64)
    out = ["--out", str(tmp_path / "o")]
    assert "cannot load checkpoint" in _exit_message([str(cloud), "--checkpoint", str(junk), *out])
    assert "not found" in _exit_message([str(cloud), "--checkpoint", str(tmp_path / "none"), *out])
    assert "--device" in _exit_message([str(cloud), "--device", "tpu", "--checkpoint", tiny_model_path])
    ply = tmp_path / "scan.ply"
    trimesh.PointCloud(scene["points"][:100, :3]).export(ply)
    message = _exit_message([str(ply), "--checkpoint", tiny_model_path, "--out", str(tmp_path)])
    assert "would overwrite the input" in message


def test_cli_errors_print_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tun3d.predict", str(tmp_path / "missing.ply")],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr and "error: input" in proc.stderr and "does not exist" in proc.stderr


def test_help_renders(capsys):
    with pytest.raises(SystemExit) as exc:
        predict.parse_args(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for phrase in ("--demo", "--dust3r", "--align {none,auto}", ".ply", "posed", "SpatialLM", "_bev.png"):
        assert phrase in text


# ------------------------------------------------------------------- units, floor and colours

def _room(rng, n=3000, size=(5.0, 4.0, 2.5)):
    """Points on the floor, ceiling and four walls of a box room [0,size], rgb 0-255 -> [n,6]."""
    sx, sy, sz = size
    u = rng.uniform(size=(n, 2))
    face = rng.integers(0, 6, n)
    xyz = np.zeros((n, 3))
    xyz[face < 2] = np.c_[u[face < 2] * [sx, sy], np.where(face[face < 2] == 0, 0.0, sz)]
    for k, (axis, value) in enumerate([(0, 0.0), (0, sx), (1, 0.0), (1, sy)]):
        m = face == k + 2
        other = 1 - axis
        xyz[m, axis] = value
        xyz[m, other] = u[m, 0] * size[other]
        xyz[m, 2] = u[m, 1] * sz
    return np.c_[xyz, rng.uniform(0, 255, (n, 3))].astype(np.float32)


def test_units_are_detected_from_the_extent(capsys):
    metres = _room(np.random.default_rng(0))
    for factor, word in ((1.0, None), (100.0, "centimetres"), (1000.0, "millimetres")):
        cloud = metres.copy()
        cloud[:, :3] *= factor
        got = predict.check_units_and_floor(cloud, "none", None)
        out = capsys.readouterr().out
        np.testing.assert_allclose(got, metres, rtol=1e-6, atol=1e-5)
        assert (word is None and "assumed" not in out) or f"assumed: {word}" in out
    # a room in metres far from the origin is not mistaken for centimetres (extent per axis)
    far = metres + np.array([800, -600, 0, 0, 0, 0], np.float32)
    np.testing.assert_allclose(predict.check_units_and_floor(far, "none", None), far)
    # a large room in centimetres (18 m) is not mistaken for millimetres, a 2.5 m room in mm is not cm
    hall = _room(np.random.default_rng(1), size=(18.0, 9.0, 3.0))
    cm = hall.copy()
    cm[:, :3] *= 100
    np.testing.assert_allclose(predict.check_units_and_floor(cm, "none", None), hall, rtol=1e-6, atol=1e-4)
    small = _room(np.random.default_rng(2), size=(2.5, 2.2, 2.4))
    mm = small.copy()
    mm[:, :3] *= 1000
    np.testing.assert_allclose(predict.check_units_and_floor(mm, "none", None), small, rtol=1e-6, atol=1e-4)
    # --scale replaces the guess
    scaled = predict.check_units_and_floor(metres * np.array([10, 10, 10, 1, 1, 1], np.float32), "none", 0.1)
    np.testing.assert_allclose(scaled, metres, rtol=1e-6, atol=1e-5)
    assert "applied: --scale 0.1" in capsys.readouterr().out


def test_floor_is_moved_to_zero(capsys):
    room = _room(np.random.default_rng(3))
    lifted = room + np.array([0, 0, 1.3, 0, 0, 0], np.float32)
    got = predict.check_units_and_floor(lifted, "none", None)
    expected = lifted.copy()
    expected[:, 2] -= np.percentile(lifted[:, 2], 0.5)         # the 0.5 % height quantile goes to 0
    np.testing.assert_allclose(got, expected, atol=1e-6)
    assert abs(np.percentile(got[:, 2], 0.5)) < 1e-6 and "moved the floor" in capsys.readouterr().out
    near = room + np.array([0, 0, 0.03, 0, 0, 0], np.float32)  # within 5 cm: left alone
    np.testing.assert_array_equal(predict.check_units_and_floor(near, "none", None), near)
    assert "moved the floor" not in capsys.readouterr().out
    tall = _room(np.random.default_rng(4), size=(3.0, 3.0, 8.0))
    predict.check_units_and_floor(tall, "none", None)
    assert "--align auto" in capsys.readouterr().out


def test_colours_are_brought_to_0_255(capsys):
    room = _room(np.random.default_rng(5))
    unit = room.copy()
    unit[:, 3:] /= 255.0
    np.testing.assert_allclose(predict.check_units_and_floor(unit, "none", None), room, atol=1e-3)
    assert "colours in 0-1" in capsys.readouterr().out
    deep = room.copy()
    deep[:, 3:] *= 65535.0 / 255.0
    np.testing.assert_allclose(predict.check_units_and_floor(deep, "none", None), room, atol=1e-3)
    assert "16-bit colours" in capsys.readouterr().out
    np.testing.assert_array_equal(predict.check_units_and_floor(room, "none", None), room)
    assert capsys.readouterr().out == ""
    with pytest.raises(ValueError, match="non-empty"):
        predict.check_units_and_floor(np.zeros((0, 6), np.float32), "none", None)
