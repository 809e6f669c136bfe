"""End-to-end tests of ``python -m eval.run`` (called in-process through ``main``) with a small,
randomly initialised model: the files it writes and what they contain, and its error exits."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from eval import run
from eval.metrics import detection_map, layout_f1
from tun3d.data.synthetic import SCANNET18, generate_scene
from tun3d.io.export import from_json
from tun3d.model import TUN3D

SEED = 1_000_000  # eval.run's default first synthetic seed


def _run(tiny_model_path, out, *extra):
    run.main(["--checkpoint", tiny_model_path, "--out", str(out), "--device", "cpu", *extra])
    with open(out / "metrics.json") as f:
        text = f.read()
    metrics = json.loads(text, parse_constant=lambda c: pytest.fail(f"metrics.json holds {c}"))
    return metrics, (out / "metrics.md").read_text()


def test_points_modality_writes_metrics_table_and_predictions(tiny_model_path, tmp_path):
    metrics, table = _run(tiny_model_path, tmp_path, "--modality", "points", "--scenes", "2")
    scenes = [generate_scene(SEED + i) for i in range(2)]
    assert metrics["n_scenes"] == 2 and metrics["modality"] == "points" and metrics["device"] == "cpu"

    # the written predictions are what was scored: rescoring them gives the reported metrics
    preds = [from_json(tmp_path / "predictions" / f"{s['name']}.json") for s in scenes]
    assert sorted(os.listdir(tmp_path / "predictions")) == sorted(f"{s['name']}.json" for s in scenes)
    det = detection_map(preds, scenes, nan_mean=True)
    lay = layout_f1(preds, scenes)
    for key in ("mAP@0.25", "mAP@0.5"):
        assert metrics[key] == pytest.approx(float(det[key]), abs=1e-12)
    assert metrics["layout_f1"] == pytest.approx(float(lay["f1"]), abs=1e-12)
    assert metrics["layout_precision"] == pytest.approx(float(lay["precision"]), abs=1e-12)
    assert "layout" not in metrics  # the synthetic scenes have walls
    # the GT walls score every wall, plus floor and ceiling where the room has 4 corners
    tp = sum(len(s["walls"]) + 2 * (len(s["walls"]) == 4) for s in scenes)
    recall = tp / sum(s["n_quads_eval"] for s in scenes)
    assert metrics["layout_f1_gt_walls"] == pytest.approx(2 * recall / (1 + recall), abs=1e-12)

    present = set(np.concatenate([s["labels"] for s in scenes]).tolist())
    for key in ("AP@0.25", "AP@0.5"):
        assert list(metrics[key]) == list(SCANNET18)
        for label, name in enumerate(SCANNET18):
            ap = metrics[key][name]
            if label in present:
                assert 0.0 <= ap <= 1.0 and ap == pytest.approx(float(det[key][label]), abs=1e-12)
            else:
                assert ap is None  # no ground truth of that class: null, not NaN
        valid = [v for v in metrics[key].values() if v is not None]
        assert metrics["m" + key] == pytest.approx(sum(valid) / len(valid), abs=1e-12)
    assert set(metrics["timings_ms"]) == {"predict"} and metrics["timings_ms"]["predict"] > 0

    # one prediction file equals the model's own output on that scene
    model = TUN3D.from_checkpoint(tiny_model_path)
    direct = model.predict(scenes[0]["points"], dataset="synthetic")
    np.testing.assert_allclose(preds[0]["boxes"], direct["boxes"].numpy(), atol=1e-6)
    np.testing.assert_array_equal(preds[0]["labels"], direct["labels"].numpy())
    np.testing.assert_allclose(preds[0]["walls"], direct["walls"].numpy().reshape(-1, 4, 3), atol=1e-6)
    assert preds[0]["class_names_of_boxes"] == [SCANNET18[i] for i in direct["labels"].tolist()]

    # the Markdown report: one row per class, then the summary rows
    lines = table.splitlines()
    assert lines[0] == "## synthetic, points (cpu)"
    for label, name in enumerate(SCANNET18):
        ap25, ap50 = metrics["AP@0.25"][name], metrics["AP@0.5"][name]
        cell = lambda v: "-" if v is None else f"{100 * v:.1f}"  # noqa: E731
        assert f"| {name} | {cell(ap25)} | {cell(ap50)} |" in lines
    assert "| scenes | 2 |" in lines
    assert f"| mAP@0.25 | {100 * metrics['mAP@0.25']:.1f} |" in lines
    assert f"| layout f1 | {100 * metrics['layout_f1']:.1f} |" in lines
    assert f"| layout f1 of the GT walls (the metric's ceiling) | {100 * metrics['layout_f1_gt_walls']:.1f} |" in lines
    assert f"| predict (median ms/scene) | {metrics['timings_ms']['predict']:.1f} |" in lines


def test_layout_metrics_are_left_out_with_a_note_without_gt_walls(tiny_model_path, tmp_path, monkeypatch):
    import tun3d.data.synthetic as synthetic
    generate = synthetic.generate_scene
    monkeypatch.setattr(synthetic, "generate_scene", lambda seed: dict(
        generate(seed, max_points=20000), walls=np.zeros((0, 4, 3), np.float32)))
    metrics, table = _run(tiny_model_path, tmp_path, "--scenes", "1")
    assert not {"layout_precision", "layout_recall", "layout_f1", "layout_f1_gt_walls"} & set(metrics)
    assert metrics["layout"] == "not evaluated: no scene has ground-truth walls"
    assert "| layout | not evaluated: no scene has ground-truth walls |" in table.splitlines()
    assert "layout f1" not in table


def test_posed_modality_fuses_rendered_rgbd(tiny_model_path, tmp_path):
    metrics, table = _run(tiny_model_path, tmp_path, "--modality", "posed", "--scenes", "1", "--frames", "3")
    name = generate_scene(SEED, with_points=False)["name"]
    assert metrics["modality"] == "posed" and metrics["n_scenes"] == 1
    assert set(metrics["timings_ms"]) == {"reconstruction", "predict"}
    assert metrics["timings_ms"]["reconstruction"] > 0
    assert f"| reconstruction (median ms/scene) | {metrics['timings_ms']['reconstruction']:.1f} |" in table
    pred = from_json(tmp_path / "predictions" / f"{name}.json")
    assert pred["boxes"].shape[1] == 6 and len(pred["labels"]) == len(pred["boxes"])
    assert all(0 <= label < len(SCANNET18) for label in pred["labels"].tolist())
    assert math.isfinite(metrics["mAP@0.25"]) and 0 <= metrics["layout_f1"] <= 1


def test_unposed_without_dust3r_exits_with_a_message(tiny_model_path, tmp_path):
    with pytest.raises(SystemExit) as exc:
        run.main(["--modality", "unposed", "--scenes", "1", "--checkpoint", tiny_model_path, "--out", str(tmp_path)])
    message = str(exc.value.code)
    assert message.startswith("error:") and "--dust3r PATH" in message and "unposed" in message
    assert not (tmp_path / "metrics.json").exists()


@pytest.mark.parametrize("args, phrase", [
    (["--scenes", "0"], "--scenes must be >= 1"),
    (["--frames", "0", "--modality", "posed"], "--frames must be >= 1"),
    (["--device", "tpu"], "--device"),
    (["--dataset", "scannet"], "needs --data-root"),
    (["--dataset", "scannet", "--data-root", "/nonexistent/tree"], "does not exist"),
])
def test_bad_arguments_exit_with_a_message(tiny_model_path, tmp_path, args, phrase):
    with pytest.raises(SystemExit) as exc:
        run.main(["--checkpoint", tiny_model_path, "--out", str(tmp_path), *args])
    assert str(exc.value.code).startswith("error:") and phrase in str(exc.value.code)


def test_bad_checkpoints_exit_with_a_message(tmp_path):
    with pytest.raises(SystemExit) as exc:
        run.main(["--scenes", "1", "--checkpoint", str(tmp_path / "missing.safetensors"), "--out", str(tmp_path)])
    assert "not found" in str(exc.value.code)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file" * 4)
    with pytest.raises(SystemExit) as exc:
        run.main(["--scenes", "1", "--checkpoint", str(junk), "--out", str(tmp_path)])
    assert "cannot load checkpoint" in str(exc.value.code)


def test_cli_error_prints_no_traceback(tiny_model_path, tmp_path):
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, "-m", "eval.run", "--modality", "unposed", "--scenes", "1",
                           "--checkpoint", tiny_model_path, "--out", str(tmp_path)],
                          cwd=repo, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr and "error: the unposed modality needs" in proc.stderr


def test_help_renders(capsys):
    with pytest.raises(SystemExit) as exc:
        run.parse_args(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for phrase in ("--modality {points,posed,unposed}", "--dust3r", "metrics.json", "null", "TSDF"):
        assert phrase in text


def test_shipped_demo_model_quality(one_thread):
    """Regression guard for the shipped demo model on 6 held-out generated rooms (seeds from
    1,000,000; training used seeds 0-799). Measured when it was shipped: mAP@0.25 0.941,
    mAP@0.5 0.882, layout F1 0.831 on these rooms (0.951 / 0.866 / 0.851 on 50)."""
    from eval.scenes import SyntheticScenes
    from tun3d.predict import DEMO_CHECKPOINT
    if not os.path.isfile(DEMO_CHECKPOINT):
        pytest.skip("tun3d/weights/synthetic_demo.safetensors is not present")
    model = TUN3D.from_checkpoint(DEMO_CHECKPOINT).eval()
    scenes = SyntheticScenes(6, 1_000_000)
    metrics = run.evaluate_scenes(model, scenes, scenes.classes, progress=False)
    assert metrics["mAP@0.25"] > 0.9 and metrics["mAP@0.5"] > 0.8, metrics
    assert metrics["layout_f1"] > 0.7, metrics
