"""DUSt3R model: checkpoint names/shapes, parts against slow references, loading, pair inference,
and image preprocessing / pair graphs."""
import argparse
import json
import math
import os

import numpy as np
import pytest
import torch

from tun3d.recon import images as I
from tun3d.recon.dust3r import (DUSt3R, RoPE2D, infer_pairs, load_dust3r, parse_model_string,
                                patch_positions)

OFFICIAL = ("AsymmetricCroCo3DStereo(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', "
            "img_size=(512, 512), head_type='dpt', output_mode='pts3d', depth_mode=('exp', -inf, "
            "inf), conf_mode=('exp', 1, inf), enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, "
            "dec_embed_dim=768, dec_depth=12, dec_num_heads=12)")


def _fixture(shared_data):
    path = os.path.join(shared_data, "dust3r", "dust3r_vitl_512_dpt_state_dict.tsv")
    out = {}
    for line in open(path):
        if line.startswith("#") or not line.strip():
            continue
        name, shape = line.rstrip("\n").split("\t")
        out[name] = tuple(int(s) for s in shape.split("x"))
    return out


def test_state_dict_matches_published_checkpoint(shared_data):
    ref = _fixture(shared_data)
    assert len(ref) == 1009
    with torch.device("meta"):
        model = DUSt3R(**parse_model_string(OFFICIAL))
    mine = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert set(mine) == set(ref)
    assert mine == ref
    assert list(mine) == list(ref)  # same order too


def test_parse_model_string():
    kw = parse_model_string(OFFICIAL)
    assert kw["rope_freq"] == 100.0 and kw["enc_depth"] == 24 and kw["dec_num_heads"] == 12
    assert kw["depth_mode"] == ("exp", -math.inf, math.inf) and kw["conf_mode"] == ("exp", 1, math.inf)
    with pytest.raises(ValueError, match="unsupported"):
        parse_model_string("M(evil=__import__('os'))")
    with pytest.raises(ValueError):
        parse_model_string("M(enc_depth=__import__('os').getpid())")
    with pytest.raises(ValueError, match="RoPE"):
        parse_model_string("M(pos_embed='cosine')")


def _rope_reference(t, pos, freq):
    """Slow 2D RoPE: channel pairs (k, k + q) of each axis half rotate by pos * freq^(-2k/half)."""
    t = t.double().numpy()
    out = t.copy()
    d = t.shape[-1]
    half, q = d // 2, d // 4
    for axis in (0, 1):
        for k in range(q):
            theta = pos[:, axis].double().numpy() * freq ** (-2 * k / half)
            a, b = axis * half + k, axis * half + k + q
            c, s = np.cos(theta), np.sin(theta)
            out[..., a] = t[..., a] * c - t[..., b] * s
            out[..., b] = t[..., b] * c + t[..., a] * s
    return torch.from_numpy(out)


def test_rope_matches_reference_and_is_relative():
    torch.manual_seed(0)
    pos = patch_positions(3, 5, "cpu")
    assert pos.tolist()[:6] == [[0, 0], [0, 1], [0, 2], [0, 3], [0, 4], [1, 0]]
    t = torch.randn(2, 3, 15, 16, dtype=torch.float64)
    rope = RoPE2D(100.0)
    got = RoPE2D.rotate(t, rope.tables(pos, 16, torch.float64))
    torch.testing.assert_close(got, _rope_reference(t, pos, 100.0), rtol=1e-6, atol=1e-6)
    # attention logits depend only on relative positions: shift every position by (2, 7)
    q, k = torch.randn(2, 1, 15, 16, dtype=torch.float64).unbind(0)
    logits = [RoPE2D.rotate(q, rope.tables(p, 16, torch.float64))
              @ RoPE2D.rotate(k, rope.tables(p, 16, torch.float64)).transpose(-1, -2)
              for p in (pos, pos + torch.tensor([2, 7]))]
    torch.testing.assert_close(logits[0], logits[1])
    with pytest.raises(ValueError, match="divisible by 4"):
        rope.tables(pos, 6, torch.float32)


def test_attention_matches_dense_softmax():
    torch.manual_seed(1)
    model = DUSt3R.small().double()
    blk = model.dec_blocks[0]
    x, y = torch.randn(2, 12, 24, dtype=torch.float64), torch.randn(2, 12, 24, dtype=torch.float64)
    cs = model.rope_tables((48, 64), 2, 24, torch.float64, "cpu")

    def dense(q, k, v):  # [B,h,N,d]
        w = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1)
        return w @ v

    def heads(t):
        return t.view(2, 12, 2, 12).transpose(1, 2)

    def merge(t):
        return t.transpose(1, 2).reshape(2, 12, 24)

    qkv = blk.attn.qkv(x).view(2, 12, 3, 24)
    q, k, v = (heads(qkv[:, :, i]) for i in range(3))
    ref = blk.attn.proj(merge(dense(RoPE2D.rotate(q, cs), RoPE2D.rotate(k, cs), v)))
    torch.testing.assert_close(blk.attn(x, cs), ref)
    ca = blk.cross_attn
    ref = ca.proj(merge(dense(RoPE2D.rotate(heads(ca.projq(x)), cs),
                              RoPE2D.rotate(heads(ca.projk(y)), cs), heads(ca.projv(y)))))
    torch.testing.assert_close(ca(x, y, cs, cs), ref)


def test_tiny_model_end_to_end_cpu():
    torch.manual_seed(2)
    model = DUSt3R.small().eval()
    img = torch.rand(2, 3, 48, 64) * 2 - 1
    with torch.no_grad():
        p1, p2 = model(img[:1], img[1:])
    assert p1["pts3d"].shape == (1, 48, 64, 3) and p2["pts3d_in_other_view"].shape == (1, 48, 64, 3)
    assert p1["conf"].shape == (1, 48, 64) and p2["conf"].shape == (1, 48, 64)
    for t in (p1["pts3d"], p1["conf"], p2["pts3d_in_other_view"], p2["conf"]):
        assert torch.isfinite(t).all()
    assert (p1["conf"] >= 1).all() and (p2["conf"] >= 1).all()
    # odd token grid (3 x 5): the stride-32 DPT branch is cropped back to the token grid
    with torch.no_grad():
        q1, _ = model(img[:1, :, :, :80].new_zeros(1, 3, 48, 80), torch.zeros(1, 3, 48, 80))
    assert q1["pts3d"].shape == (1, 48, 80, 3)
    with pytest.raises(ValueError, match="multiples of 16"):
        model(torch.zeros(1, 3, 40, 64), torch.zeros(1, 3, 40, 64))
    with pytest.raises(ValueError, match="one shape"):
        model(torch.zeros(1, 3, 48, 64), torch.zeros(1, 3, 64, 48))


def test_output_activations():
    model = DUSt3R.small()
    head = model.downstream_head1
    raw = torch.tensor([[0.3, -0.4, 1.2, 0.7]])  # pretend DPT output at one pixel
    xyz, c = raw[:, :3], raw[:, 3]
    d = xyz.norm()
    head.dpt.forward = lambda tokens, hw: raw.view(1, 4, 1, 1)
    out = head(None, (1, 1))
    torch.testing.assert_close(out["pts3d"].view(3), xyz.view(3) / d * math.expm1(d.item()))
    torch.testing.assert_close(out["conf"].view(1), 1 + c.exp())


def test_infer_pairs_matches_forward(device, monkeypatch):
    # true fp32 on CUDA: cuDNN convolutions (the DPT heads) default to TF32
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
    monkeypatch.setattr(torch.backends.cuda.matmul, "allow_tf32", False)
    torch.manual_seed(3)
    model = DUSt3R.small().to(device).eval()
    imgs = torch.rand(3, 3, 32, 48, device=device) * 2 - 1
    pairs = I.make_pairs(3, "complete")
    out = infer_pairs(model, imgs, pairs, batch_size=4, device=device, amp=False)
    assert out["pts3d_1"].shape == (6, 32, 48, 3) and out["conf_2"].shape == (6, 32, 48)
    with torch.no_grad():
        for p, (i, j) in enumerate(pairs):
            p1, p2 = model(imgs[i:i + 1], imgs[j:j + 1])
            torch.testing.assert_close(out["pts3d_1"][p], p1["pts3d"][0], rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(out["conf_1"][p], p1["conf"][0], rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(out["pts3d_2"][p], p2["pts3d_in_other_view"][0],
                                       rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(out["conf_2"][p], p2["conf"][0], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="pair indices"):
        infer_pairs(model, imgs, [(0, 3)], device=device)


@pytest.mark.gpu
def test_infer_pairs_bf16_close_to_fp32():
    torch.manual_seed(4)
    model = DUSt3R.small().cuda().eval()
    imgs = torch.rand(2, 3, 32, 48, device="cuda") * 2 - 1
    a = infer_pairs(model, imgs, [(0, 1)], device="cuda", amp=False)
    b = infer_pairs(model, imgs, [(0, 1)], device="cuda", amp=True)
    rel = (a["pts3d_1"] - b["pts3d_1"]).norm(dim=-1) / a["pts3d_1"].norm(dim=-1).clamp(min=1e-3)
    assert rel.median() < 0.05


def _tiny_string(model):
    c = model.config
    return ("AsymmetricCroCo3DStereo(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', "
            "img_size=(512, 512), head_type='dpt', output_mode='pts3d', depth_mode=('exp', -inf, "
            f"inf), conf_mode=('exp', 1, inf), enc_embed_dim={c['enc_embed_dim']}, "
            f"enc_depth={c['enc_depth']}, enc_num_heads={c['enc_num_heads']}, "
            f"dec_embed_dim={c['dec_embed_dim']}, dec_depth={c['dec_depth']}, "
            f"dec_num_heads={c['dec_num_heads']}, dpt_layer_dims={c['dpt_layer_dims']}, "
            f"dpt_feature_dim={c['dpt_feature_dim']})")


def _outputs(model, img):
    with torch.no_grad():
        p1, p2 = model(img[:1], img[1:])
    return torch.cat([p1["pts3d"].flatten(), p2["pts3d_in_other_view"].flatten(), p1["conf"].flatten()])


class _NotAllowed:  # a pickled object of an arbitrary class must be refused
    pass


def test_load_pth_and_safetensors(tmp_path):
    torch.manual_seed(5)
    model = DUSt3R.small().eval()
    img = torch.rand(2, 3, 32, 48) * 2 - 1
    ref = _outputs(model, img)
    args = argparse.Namespace(model=_tiny_string(model), lr=1e-4, epochs=10)
    # official layout: {"model", "args"}; dec_blocks2 absent -> copied from dec_blocks
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("dec_blocks2.")}
    pth = tmp_path / "ckpt.pth"
    torch.save({"model": state, "args": args}, pth)
    loaded = load_dust3r(pth)
    for k, v in loaded.state_dict().items():
        src = model.state_dict()[k.replace("dec_blocks2.", "dec_blocks.")]
        assert torch.equal(v, src), k
    # the shared DPT convs stay one module after loading
    s = loaded.downstream_head1.dpt.scratch
    assert s.layer_rn[2] is s.layer3_rn
    full = {"model": model.state_dict(), "args": args}
    torch.save(full, pth)
    torch.testing.assert_close(_outputs(load_dust3r(pth), img), ref)
    # safetensors (one copy of the shared convs) + config.json, loaded from the folder
    from safetensors.torch import save_file
    st = {k: v.contiguous() for k, v in model.state_dict().items() if ".scratch.layer_rn." not in k}
    save_file(st, str(tmp_path / "model.safetensors"))
    cfg = {k: model.config[k] for k in ("enc_embed_dim", "enc_depth", "enc_num_heads",
                                         "dec_embed_dim", "dec_depth", "dec_num_heads",
                                         "dpt_layer_dims", "dpt_feature_dim")}
    # the Hub mixin's layout: nested croco_kwargs, infinities as strings, extra keys
    cfg = {"croco_kwargs": dict(cfg, pos_embed="RoPE100"), "head_type": "dpt",
           "output_mode": "pts3d", "depth_mode": ["exp", "-Infinity", "Infinity"],
           "conf_mode": ["exp", 1, "Infinity"], "freeze": "none", "landscape_only": False}
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    torch.testing.assert_close(_outputs(load_dust3r(tmp_path), img), ref)
    # arbitrary pickled objects are refused unless the user opts in
    torch.save({"model": model.state_dict(), "args": args, "x": _NotAllowed()}, pth)
    with pytest.raises(RuntimeError, match="allow_pickle=True"):
        load_dust3r(pth)
    torch.testing.assert_close(_outputs(load_dust3r(pth, allow_pickle=True), img), ref)


def test_missing_checkpoint_explains_how_to_get_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="naver/DUSt3R_ViTLarge_BaseDecoder_512_dpt"):
        load_dust3r(tmp_path / "nope.pth")


# ---------------------------------------------------------------- images and pair graphs
def test_preprocess_640x480_and_intrinsics():
    rgb = (np.arange(480 * 640 * 3) % 251).astype(np.uint8).reshape(480, 640, 3)
    out, plan = I.preprocess_image(rgb, 512)
    assert out.shape == (384, 512, 3) and plan.crop_xy == (0, 0)
    K = np.array([[577.9, 0, 319.5], [0, 578.7, 239.5], [0, 0, 1]])
    K2 = I.adjust_intrinsics(K, plan)
    # a pixel centre maps to itself scaled by 0.8 about the (-0.5, -0.5) corner
    np.testing.assert_allclose(K2[0], [577.9 * 0.8, 0, 255.5])
    np.testing.assert_allclose(K2[1], [0, 578.7 * 0.8, 191.5])
    # 1296x968 -> resize to 512x382 -> crop rows to 368 (multiple of 16), centred
    _, plan = I.preprocess_image(np.zeros((968, 1296, 3), np.uint8), 512)
    assert plan.resized_hw == (382, 512) and plan.out_hw == (368, 512) and plan.crop_xy == (0, 7)
    # square: 4:3 crop unless square_ok
    assert I.preprocess_image(np.zeros((300, 300, 3), np.uint8), 512)[1].out_hw == (384, 512)
    assert I.preprocess_image(np.zeros((300, 300, 3), np.uint8), 512, True)[1].out_hw == (512, 512)
    assert I.preprocess_image(np.zeros((480, 640, 3), np.uint8), 224)[1].out_hw == (224, 224)
    with pytest.raises(ValueError, match="uint8"):
        I.preprocess_image(np.zeros((48, 64, 3), np.float32))


def test_load_images_normalisation_and_depth(tmp_path):
    import cv2
    rgb = np.zeros((60, 80, 3), np.uint8)
    rgb[..., 0] = 255  # red
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    data = I.load_images([path, rgb], size=64)
    assert data["img"].shape == (2, 3, 48, 64)
    torch.testing.assert_close(data["img"][:, 0], torch.ones(2, 48, 64))
    torch.testing.assert_close(data["img"][:, 1:], -torch.ones(2, 2, 48, 64))
    assert data["rgb"].dtype == np.uint8 and (data["rgb"][..., 0] == 255).all()
    depth = np.tile(np.arange(80, dtype=np.float32), (60, 1))
    d = I.resize_depth(depth, data["plans"][0])
    assert d.shape == (48, 64) and set(np.unique(d)) <= set(range(80))  # nearest: no mixing
    with pytest.raises(FileNotFoundError):
        I.load_images([tmp_path / "missing.png"])
    with pytest.raises(ValueError, match="different network sizes"):
        I.load_images([rgb, np.zeros((80, 60, 3), np.uint8)], size=64)


def _ref_pairs(n, kind, k, cyclic):
    """Independent statement of each graph: the set of undirected edges."""
    e = set()
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            d = (j - i) % n if cyclic else j - i
            dd = min(d, n - d) if cyclic else abs(j - i)
            if kind == "complete":
                e.add((min(i, j), max(i, j)))
            elif kind == "swin" and (1 <= d <= k):
                e.add((min(i, j), max(i, j)))
            elif kind == "logwin" and dd in [2 ** t for t in range(k)]:
                e.add((min(i, j), max(i, j)))
    return e


@pytest.mark.parametrize("n", [2, 5, 9])
def test_pair_graphs(n):
    for name, kind, k, cyc in [("complete", "complete", 0, False), ("swin-2", "swin", 2, True),
                               ("swin-3-noncyclic", "swin", 3, False), ("swin", "swin", 3, True),
                               ("logwin-3", "logwin", 3, True),
                               ("logwin-2-noncyclic", "logwin", 2, False)]:
        pairs = I.make_pairs(n, name)
        half = pairs[:len(pairs) // 2]
        assert set(half) == _ref_pairs(n, kind, k, cyc), name
        assert pairs[len(half):] == [(j, i) for i, j in half]
        assert len(set(pairs)) == len(pairs) and all(i != j for i, j in pairs)
    assert len(I.make_pairs(45, "complete")) == 45 * 44
    assert I.make_pairs(n, "oneref-1", symmetrize=False) == [(1, j) for j in range(n) if j != 1]
    with pytest.raises(ValueError, match="unknown scene graph"):
        I.make_pairs(n, "star")
    with pytest.raises(ValueError):
        I.make_pairs(1)
