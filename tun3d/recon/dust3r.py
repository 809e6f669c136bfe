"""DUSt3R (ViT-L encoder, base decoder, DPT heads), checkpoint-compatible with the published model.

The network takes two images ``[B,3,H,W]`` (normalised to [-1, 1], H and W multiples of 16) and
predicts, for every pixel of both, a 3D point in the FIRST camera's frame plus a confidence >= 1:
``pred1 = {"pts3d" [B,H,W,3], "conf" [B,H,W]}``, ``pred2 = {"pts3d_in_other_view", "conf"}``.

Structure (names follow the checkpoint, see ``/shared/data/dust3r/*_state_dict.tsv``):
- ``patch_embed``: 16x16 conv to tokens; positions are the (row, col) patch indices, used by a 2D
  rotary embedding (RoPE, base frequency 100) inside every attention: the first half of each head's
  channels is rotated by the row, the second half by the column;
- ``enc_blocks`` (pre-norm ViT blocks) + ``enc_norm``, shared by both views;
- ``decoder_embed`` then two decoder stacks ``dec_blocks`` (view 1) and ``dec_blocks2`` (view 2); each
  block does self-attention, cross-attention to the other view's previous-layer tokens (normalised by
  ``norm_y``) and an MLP; ``dec_norm`` on the last layer;
- ``downstream_head1/2``: DPT heads reading the encoder output and decoder layers
  ``[dec_depth/2, 3*dec_depth/4, dec_depth]``, run in float32, with the outputs
  ``pts3d = x/|x| * expm1(|x|)`` and ``conf = 1 + exp(c)``.

``load_dust3r(path)`` reads the official ``.pth`` or the Hugging Face safetensors; it never downloads.
"""
from __future__ import annotations

import argparse
import ast
import json
import math
import os
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["DUSt3R", "load_dust3r", "infer_pairs", "HF_REPO"]

HF_REPO = "naver/DUSt3R_ViTLarge_BaseDecoder_512_dpt"
_PTH_URL = ("https://download.europe.naverlabs.com/ComputerVision/DUSt3R/"
            "DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth")


# ----------------------------------------------------------------------------------------------
# 2D rotary position embedding
# ----------------------------------------------------------------------------------------------
def patch_positions(h: int, w: int, device) -> torch.Tensor:
    """(row, col) index of every patch in row-major token order: int64 [h*w, 2]."""
    rows = torch.arange(h, device=device).repeat_interleave(w)
    cols = torch.arange(w, device=device).repeat(h)
    return torch.stack([rows, cols], dim=1)


class RoPE2D:
    """Cos/sin tables for 2D RoPE; ``rotate(t [B,heads,N,d], cs)`` applies them (d divisible by 4)."""

    def __init__(self, freq: float = 100.0):
        self.freq = float(freq)

    def tables(self, pos: torch.Tensor, head_dim: int, dtype: torch.dtype):
        """cos, sin [N, head_dim] for token positions ``pos`` [N, 2] (row, col); float64 when
        ``dtype`` is, else float32 (bf16/fp16 tokens are rotated in float32, then cast back)."""
        if head_dim % 4:
            raise ValueError(f"RoPE2D needs a head dim divisible by 4, got {head_dim}")
        half = head_dim // 2  # channels per axis
        work = torch.float64 if dtype == torch.float64 else torch.float32
        inv = 1.0 / (self.freq ** (torch.arange(0, half, 2, device=pos.device, dtype=work) / half))
        out = []
        for axis in (0, 1):
            ang = pos[:, axis].to(work)[:, None] * inv[None, :]        # [N, half/2]
            ang = torch.cat([ang, ang], dim=1)                          # [N, half]
            out.append(ang)
        ang = torch.cat(out, dim=1)                                     # [N, head_dim]
        return ang.cos(), ang.sin()

    @staticmethod
    def rotate(t: torch.Tensor, cs) -> torch.Tensor:
        cos, sin = cs
        q = t.shape[-1] // 4
        a, b, c, d = t.split(q, dim=-1)  # row half = (a, b), column half = (c, d)
        rot = torch.cat([-b, a, -d, c], dim=-1)
        return (t.to(cos.dtype) * cos + rot.to(cos.dtype) * sin).to(t.dtype)


# ----------------------------------------------------------------------------------------------
# Transformer blocks
# ----------------------------------------------------------------------------------------------
class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


def _heads(x: torch.Tensor, n_heads: int) -> torch.Tensor:
    b, n, c = x.shape
    return x.view(b, n, n_heads, c // n_heads).transpose(1, 2)


def _merge(x: torch.Tensor) -> torch.Tensor:
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


class Attention(nn.Module):
    """Self-attention with RoPE on q and k; fused ``scaled_dot_product_attention``."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, cs):
        b, n, c = x.shape
        qkv = self.qkv(x).view(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        q, k = RoPE2D.rotate(q, cs), RoPE2D.rotate(k, cs)
        return self.proj(_merge(F.scaled_dot_product_attention(q, k, v)))


class CrossAttention(nn.Module):
    """Attention of ``x`` to ``y`` (the other view) with RoPE on both sides."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.projq = nn.Linear(dim, dim)
        self.projk = nn.Linear(dim, dim)
        self.projv = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, y, cs_x, cs_y):
        h = self.num_heads
        q = RoPE2D.rotate(_heads(self.projq(x), h), cs_x)
        k = RoPE2D.rotate(_heads(self.projk(y), h), cs_y)
        v = _heads(self.projv(y), h)
        return self.proj(_merge(F.scaled_dot_product_attention(q, k, v)))


class EncoderBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x, cs):
        x = x + self.attn(self.norm1(x), cs)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.cross_attn = CrossAttention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.norm3 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.norm_y = nn.LayerNorm(dim, eps=1e-6)

    def forward(self, x, y, cs_x, cs_y):
        x = x + self.attn(self.norm1(x), cs_x)
        y = self.norm_y(y)
        x = x + self.cross_attn(self.norm2(x), y, cs_x, cs_y)
        return x + self.mlp(self.norm3(x))


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, img):
        return self.proj(img).flatten(2).transpose(1, 2)


# ----------------------------------------------------------------------------------------------
# DPT head
# ----------------------------------------------------------------------------------------------
class ResidualConvUnit(nn.Module):
    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x):
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """Adds the (refined) skip input, refines, upsamples x2 (bilinear, align_corners) and projects."""

    def __init__(self, features: int):
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x, skip=None):
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class _Upsample(nn.Module):
    def forward(self, x):
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class DPT(nn.Module):
    """DPT adapter: 4 token maps (strides 16) -> strides 4, 8, 16, 32 -> fused -> [B,C_out,H,W]."""

    def __init__(self, dim_tokens: Sequence[int], layer_dims: Sequence[int], feature_dim: int,
                 last_dim: int, num_channels: int, hooks: Sequence[int], patch_size: int):
        super().__init__()
        self.hooks = list(hooks)
        self.patch_size = patch_size
        f = feature_dim
        self.scratch = nn.Module()
        for i, d in enumerate(layer_dims):
            setattr(self.scratch, f"layer{i + 1}_rn", nn.Conv2d(d, f, 3, padding=1, bias=False))
        # the checkpoint stores these convs twice (same modules under a second name)
        self.scratch.layer_rn = nn.ModuleList(
            [getattr(self.scratch, f"layer{i + 1}_rn") for i in range(4)])
        for i in range(4):
            setattr(self.scratch, f"refinenet{i + 1}", FusionBlock(f))
        self.head = nn.Sequential(
            nn.Conv2d(f, f // 2, 3, padding=1), _Upsample(),
            nn.Conv2d(f // 2, last_dim, 3, padding=1), nn.ReLU(True),
            nn.Conv2d(last_dim, num_channels, 1))
        ld = layer_dims
        self.act_postprocess = nn.ModuleList([
            nn.Sequential(nn.Conv2d(dim_tokens[0], ld[0], 1),
                          nn.ConvTranspose2d(ld[0], ld[0], kernel_size=4, stride=4)),
            nn.Sequential(nn.Conv2d(dim_tokens[1], ld[1], 1),
                          nn.ConvTranspose2d(ld[1], ld[1], kernel_size=2, stride=2)),
            nn.Sequential(nn.Conv2d(dim_tokens[2], ld[2], 1)),
            nn.Sequential(nn.Conv2d(dim_tokens[3], ld[3], 1),
                          nn.Conv2d(ld[3], ld[3], kernel_size=3, stride=2, padding=1)),
        ])

    def forward(self, tokens: Sequence[torch.Tensor], hw: tuple[int, int]):
        nh, nw = hw[0] // self.patch_size, hw[1] // self.patch_size
        maps = []
        for i, hook in enumerate(self.hooks):
            t = tokens[hook]
            t = t.transpose(1, 2).reshape(t.shape[0], t.shape[2], nh, nw)
            maps.append(self.scratch.layer_rn[i](self.act_postprocess[i](t)))
        s = self.scratch
        p = s.refinenet4(maps[3])[:, :, :maps[2].shape[2], :maps[2].shape[3]]
        p = s.refinenet3(p, maps[2])
        p = s.refinenet2(p, maps[1])
        p = s.refinenet1(p, maps[0])
        return self.head(p)


class DPTHead(nn.Module):
    """DPT plus the output activations: ``{"pts3d" [B,H,W,3], "conf" [B,H,W]}``."""

    def __init__(self, depth_mode, conf_mode, **dpt_args):
        super().__init__()
        self.dpt = DPT(**dpt_args)
        self.depth_mode = tuple(depth_mode)
        self.conf_mode = tuple(conf_mode)

    def forward(self, tokens, hw):
        out = self.dpt(tokens, hw).permute(0, 2, 3, 1)  # [B,H,W,4]
        xyz, c = out[..., :3], out[..., 3]
        d = xyz.norm(dim=-1, keepdim=True)
        unit = xyz / d.clamp(min=1e-8)
        mode = self.depth_mode[0]
        dist = {"exp": torch.expm1, "linear": lambda v: v, "square": torch.square}[mode](d)
        cmode, vmin, vmax = self.conf_mode
        if cmode == "exp":
            conf = vmin + c.exp().clamp(max=vmax - vmin)
        else:  # sigmoid
            conf = (vmax - vmin) * torch.sigmoid(c) + vmin
        return {"pts3d": unit * dist, "conf": conf}


# ----------------------------------------------------------------------------------------------
# The model
# ----------------------------------------------------------------------------------------------
def _check_modes(depth_mode, conf_mode):
    depth_mode, conf_mode = tuple(depth_mode), tuple(conf_mode)
    if depth_mode[0] not in ("exp", "linear", "square") or tuple(depth_mode[1:]) != (
            -math.inf, math.inf):
        raise ValueError(f"depth_mode must be (exp|linear|square, -inf, inf), got {depth_mode}")
    if conf_mode[0] not in ("exp", "sigmoid") or len(conf_mode) != 3:
        raise ValueError(f"conf_mode must be (exp|sigmoid, vmin, vmax), got {conf_mode}")
    return depth_mode, conf_mode


class DUSt3R(nn.Module):
    """DUSt3R's ``AsymmetricCroCo3DStereo`` with a DPT head; defaults = the published ViT-L 512 model.

    ``img_size`` is informative (RoPE needs no fixed grid): any H, W that are multiples of
    ``patch_size`` work. ``dpt_layer_dims`` / ``dpt_feature_dim`` exist for tiny test models.
    """

    def __init__(self, enc_embed_dim: int = 1024, enc_depth: int = 24, enc_num_heads: int = 16,
                 dec_embed_dim: int = 768, dec_depth: int = 12, dec_num_heads: int = 12,
                 patch_size: int = 16, img_size=(512, 512), mlp_ratio: float = 4.0,
                 head_type: str = "dpt", output_mode: str = "pts3d",
                 depth_mode=("exp", -math.inf, math.inf), conf_mode=("exp", 1, math.inf),
                 rope_freq: float = 100.0, dpt_layer_dims=(96, 192, 384, 768),
                 dpt_feature_dim: int = 256):
        super().__init__()
        if head_type != "dpt" or output_mode != "pts3d":
            raise ValueError("only head_type='dpt' with output_mode='pts3d' is implemented, got "
                             f"{head_type!r}/{output_mode!r}")
        if dec_depth < 2:
            raise ValueError(f"dec_depth must be >= 2, got {dec_depth}")
        for name, dim, heads in (("enc", enc_embed_dim, enc_num_heads),
                                 ("dec", dec_embed_dim, dec_num_heads)):
            if dim % heads or (dim // heads) % 4:
                raise ValueError(f"{name}_embed_dim / {name}_num_heads must be a multiple of 4, "
                                 f"got {dim}/{heads}")
        depth_mode, conf_mode = _check_modes(depth_mode, conf_mode)
        self.config = dict(enc_embed_dim=enc_embed_dim, enc_depth=enc_depth,
                           enc_num_heads=enc_num_heads, dec_embed_dim=dec_embed_dim,
                           dec_depth=dec_depth, dec_num_heads=dec_num_heads, patch_size=patch_size,
                           img_size=tuple(img_size) if isinstance(img_size, Sequence) else img_size,
                           mlp_ratio=mlp_ratio, depth_mode=depth_mode, conf_mode=conf_mode,
                           rope_freq=rope_freq, dpt_layer_dims=tuple(dpt_layer_dims),
                           dpt_feature_dim=dpt_feature_dim)
        self.patch_size = patch_size
        self.rope = RoPE2D(rope_freq)
        self.enc_num_heads, self.dec_num_heads = enc_num_heads, dec_num_heads

        self.mask_token = nn.Parameter(torch.zeros(1, 1, dec_embed_dim))  # CroCo leftover, unused
        self.patch_embed = PatchEmbed(patch_size, enc_embed_dim)
        self.enc_blocks = nn.ModuleList(
            [EncoderBlock(enc_embed_dim, enc_num_heads, mlp_ratio) for _ in range(enc_depth)])
        self.enc_norm = nn.LayerNorm(enc_embed_dim, eps=1e-6)
        self.decoder_embed = nn.Linear(enc_embed_dim, dec_embed_dim)
        self.dec_blocks = nn.ModuleList(
            [DecoderBlock(dec_embed_dim, dec_num_heads, mlp_ratio) for _ in range(dec_depth)])
        self.dec_norm = nn.LayerNorm(dec_embed_dim, eps=1e-6)
        self.dec_blocks2 = nn.ModuleList(
            [DecoderBlock(dec_embed_dim, dec_num_heads, mlp_ratio) for _ in range(dec_depth)])
        head_args = dict(
            dim_tokens=[enc_embed_dim] + [dec_embed_dim] * 3, layer_dims=list(dpt_layer_dims),
            feature_dim=dpt_feature_dim, last_dim=dpt_feature_dim // 2, num_channels=4,
            hooks=[0, dec_depth * 2 // 4, dec_depth * 3 // 4, dec_depth], patch_size=patch_size)
        self.downstream_head1 = DPTHead(depth_mode, conf_mode, **head_args)
        self.downstream_head2 = DPTHead(depth_mode, conf_mode, **head_args)
        self.apply(_init_weights)

    @classmethod
    def small(cls, **overrides) -> "DUSt3R":
        """A tiny random-init model with the same structure (for tests and CPU smoke runs)."""
        args = dict(enc_embed_dim=32, enc_depth=2, enc_num_heads=2, dec_embed_dim=24,
                    dec_depth=4, dec_num_heads=2, dpt_layer_dims=(8, 16, 16, 24),
                    dpt_feature_dim=16)
        args.update(overrides)
        return cls(**args)

    # -- parts ---------------------------------------------------------------------------------
    def _check_images(self, img: torch.Tensor) -> None:
        if not isinstance(img, torch.Tensor) or img.ndim != 4 or img.shape[1] != 3:
            raise ValueError(f"images must be a [B,3,H,W] tensor, got "
                             f"{getattr(img, 'shape', type(img))}")
        if img.shape[2] % self.patch_size or img.shape[3] % self.patch_size:
            raise ValueError(f"image H, W must be multiples of {self.patch_size}, got "
                             f"{tuple(img.shape[2:])}")

    def rope_tables(self, hw, num_heads: int, dim: int, dtype, device):
        pos = patch_positions(hw[0] // self.patch_size, hw[1] // self.patch_size, device)
        return self.rope.tables(pos, dim // num_heads, dtype)

    def encode(self, img: torch.Tensor) -> torch.Tensor:
        """Encoder tokens [B, N, enc_embed_dim] of normalised images [B,3,H,W]."""
        self._check_images(img)
        x = self.patch_embed(img)
        cs = self.rope_tables(img.shape[2:], self.enc_num_heads, x.shape[-1], x.dtype, x.device)
        for blk in self.enc_blocks:
            x = blk(x, cs)
        return self.enc_norm(x)

    def decode(self, f1: torch.Tensor, f2: torch.Tensor, hw):
        """Both decoder stacks; returns two lists [enc tokens, layer 1, ..., layer L (normed)]."""
        out1, out2 = [f1], [f2]
        x1, x2 = self.decoder_embed(f1), self.decoder_embed(f2)
        cs = self.rope_tables(hw, self.dec_num_heads, x1.shape[-1], x1.dtype, x1.device)
        for blk1, blk2 in zip(self.dec_blocks, self.dec_blocks2):
            x1, x2 = blk1(x1, x2, cs, cs), blk2(x2, x1, cs, cs)
            out1.append(x1)
            out2.append(x2)
        out1[-1], out2[-1] = self.dec_norm(out1[-1]), self.dec_norm(out2[-1])
        return out1, out2

    def heads(self, dec1, dec2, hw):
        """DPT heads in float32 (autocast off, as DUSt3R does)."""
        with torch.autocast(device_type=dec1[0].device.type, enabled=False):
            pred1 = self.downstream_head1([t.float() for t in dec1], hw)
            pred2 = self.downstream_head2([t.float() for t in dec2], hw)
        return pred1, {"pts3d_in_other_view": pred2["pts3d"], "conf": pred2["conf"]}

    def forward(self, img1: torch.Tensor, img2: torch.Tensor):
        """Pairs of normalised images [B,3,H,W] (same size) -> (pred1, pred2), see module doc."""
        self._check_images(img1)
        if img1.shape != img2.shape:
            raise ValueError(f"img1 and img2 must have one shape, got {tuple(img1.shape)} and "
                             f"{tuple(img2.shape)}")
        feats = self.encode(torch.cat([img1, img2], dim=0))
        f1, f2 = feats.chunk(2, dim=0)
        hw = tuple(img1.shape[2:])
        return self.heads(*self.decode(f1, f2, hw), hw)


def _init_weights(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.xavier_uniform_(m.weight)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.LayerNorm):
        nn.init.ones_(m.weight)
        nn.init.zeros_(m.bias)


# ----------------------------------------------------------------------------------------------
# Batched pair inference
# ----------------------------------------------------------------------------------------------
@torch.no_grad()
def infer_pairs(model: DUSt3R, images: torch.Tensor, pairs, batch_size: int = 8,
                device=None, out_device=None, amp: bool | None = None) -> dict:
    """Run DUSt3R on directed image pairs.

    images: float [N,3,H,W] normalised to [-1, 1] (``tun3d.recon.images.load_images``).
    pairs: [P,2] (i, j) pairs (list or int tensor). Every image is encoded once (the encoder does not
    see the other view, so this equals DUSt3R's per-pair encoding), then pairs are decoded in batches.
    ``amp`` (default: on for CUDA) runs encoder/decoder under bf16 autocast; the heads stay fp32.
    (DUSt3R's own ``inference`` defaults to fp32: ``amp=False`` gives those numerics.)
    Returns float32 tensors on ``out_device`` (default: the compute device): ``pts3d_1`` [P,H,W,3]
    (view i in camera i), ``conf_1`` [P,H,W], ``pts3d_2`` [P,H,W,3] (view j in camera i),
    ``conf_2`` [P,H,W], and ``pairs`` int64 [P,2].
    """
    if not isinstance(images, torch.Tensor) or images.ndim != 4 or images.shape[1] != 3:
        raise ValueError("images must be a [N,3,H,W] tensor")
    pairs = torch.as_tensor(pairs, dtype=torch.int64).reshape(-1, 2)
    n = images.shape[0]
    if pairs.numel() and (pairs.min() < 0 or pairs.max() >= n):
        raise ValueError(f"pair indices must be in [0, {n}), got {pairs.min()}..{pairs.max()}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    device = torch.device(device) if device is not None else next(model.parameters()).device
    out_device = device if out_device is None else torch.device(out_device)
    amp = (device.type == "cuda") if amp is None else amp
    model = model.to(device).eval()
    hw = tuple(images.shape[2:])
    ctx = lambda: torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=amp)  # noqa
    with ctx():
        feats = torch.cat([model.encode(images[s:s + batch_size].to(device))
                           for s in range(0, n, batch_size)])
    h, w = hw
    p = pairs.shape[0]
    out = {"pts3d_1": torch.empty(p, h, w, 3, device=out_device),
           "conf_1": torch.empty(p, h, w, device=out_device),
           "pts3d_2": torch.empty(p, h, w, 3, device=out_device),
           "conf_2": torch.empty(p, h, w, device=out_device), "pairs": pairs}
    for s in range(0, p, batch_size):
        idx = pairs[s:s + batch_size].to(device)
        with ctx():
            dec1, dec2 = model.decode(feats[idx[:, 0]], feats[idx[:, 1]], hw)
        pred1, pred2 = model.heads(dec1, dec2, hw)
        out["pts3d_1"][s:s + len(idx)] = pred1["pts3d"].to(out_device)
        out["conf_1"][s:s + len(idx)] = pred1["conf"].to(out_device)
        out["pts3d_2"][s:s + len(idx)] = pred2["pts3d_in_other_view"].to(out_device)
        out["conf_2"][s:s + len(idx)] = pred2["conf"].to(out_device)
    return out


# ----------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------
_HOW_TO_GET = (
    "Download the published weights yourself (this code never downloads): either the Hugging Face "
    f"repo {HF_REPO} (model.safetensors + config.json, e.g. `huggingface-cli download {HF_REPO}`) "
    f"or the original checkpoint {_PTH_URL}; then pass the file or folder path.")

# DUSt3R constructor-string keyword -> ours (None: accepted and ignored, it changes no weights)
_ARG_MAP = {"enc_embed_dim": "enc_embed_dim", "enc_depth": "enc_depth",
            "enc_num_heads": "enc_num_heads", "dec_embed_dim": "dec_embed_dim",
            "dec_depth": "dec_depth", "dec_num_heads": "dec_num_heads",
            "patch_size": "patch_size", "img_size": "img_size", "mlp_ratio": "mlp_ratio",
            "head_type": "head_type", "output_mode": "output_mode", "depth_mode": "depth_mode",
            "conf_mode": "conf_mode", "pos_embed": None, "patch_embed_cls": None,
            "landscape_only": None, "freeze": None, "norm_im2_in_dec": None,
            # ours (tiny test models)
            "rope_freq": "rope_freq", "dpt_layer_dims": "dpt_layer_dims",
            "dpt_feature_dim": "dpt_feature_dim"}


def _literal(node: ast.AST):
    """ast.literal_eval that also accepts ``inf`` / ``-inf`` (as written in DUSt3R's strings)."""
    if isinstance(node, ast.Name) and node.id == "inf":
        return math.inf
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        return -_literal(node.operand)
    if isinstance(node, (ast.Tuple, ast.List)):
        return tuple(_literal(e) for e in node.elts)
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "float":
        return float(ast.literal_eval(node.args[0]))
    return ast.literal_eval(node)


def parse_model_string(text: str) -> dict:
    """Constructor kwargs from DUSt3R's ``args.model`` string, parsed (never evaluated)."""
    tree = ast.parse(text.strip(), mode="eval").body
    if not isinstance(tree, ast.Call):
        raise ValueError(f"not a constructor call: {text!r}")
    kwargs = {}
    for kw in tree.keywords:
        if kw.arg not in _ARG_MAP:
            raise ValueError(f"unsupported DUSt3R argument {kw.arg!r} in {text!r}")
        value = _literal(kw.value)
        if kw.arg == "pos_embed":
            if not (isinstance(value, str) and value.startswith("RoPE")):
                raise ValueError(f"only RoPE position embeddings are supported, got {value!r}")
            kwargs["rope_freq"] = float(value[4:])
        elif kw.arg == "norm_im2_in_dec" and value is not True:
            raise ValueError("norm_im2_in_dec=False is not supported")
        elif _ARG_MAP[kw.arg]:
            kwargs[_ARG_MAP[kw.arg]] = value
    return kwargs


def _json_value(v):
    """JSON config values: lists -> tuples, "Infinity"/"-Infinity" strings -> floats."""
    if isinstance(v, list):
        return tuple(_json_value(e) for e in v)
    if isinstance(v, str) and v.lstrip("+-").lower() in ("inf", "infinity"):
        return -math.inf if v.startswith("-") else math.inf
    return v


def _config_kwargs(raw: dict) -> dict:
    """Constructor kwargs from a Hugging Face ``config.json`` (keys we do not know are ignored:
    a different architecture then fails the strict weight loading)."""
    raw = dict(raw)
    raw.update(raw.pop("croco_kwargs", None) or {})
    kwargs = {}
    for k, v in raw.items():
        if k == "pos_embed":
            kwargs.update(parse_model_string(f"M(pos_embed={v!r})"))
        elif _ARG_MAP.get(k):
            kwargs[_ARG_MAP[k]] = _json_value(v)
    return kwargs


def _load_pth(path: str, allow_pickle: bool):
    # The official .pth is {"model": state_dict, "args": argparse.Namespace}. torch's weights_only
    # unpickler refuses the Namespace; we allow exactly that one plain container class (its state is
    # the training options: strings and numbers), never arbitrary globals. Anything else needs an
    # explicit allow_pickle=True, which runs the full unpickler: only for files you trust.
    if allow_pickle:
        return torch.load(path, map_location="cpu", weights_only=False)
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle refused something beyond tensors/containers/Namespace
        raise RuntimeError(
            f"could not load {path} with torch.load(weights_only=True) (plus argparse.Namespace): "
            f"{err}. If you trust this file, call load_dust3r(path, allow_pickle=True).") from err


def _complete_state(state: dict) -> dict:
    """Fill names the file may lack: ``dec_blocks2`` (copied from ``dec_blocks``, as DUSt3R does)
    and the DPT ``scratch.layerK_rn`` / ``scratch.layer_rn.{K-1}`` aliases (safetensors stores a
    shared tensor once)."""
    state = dict(state)
    if not any(k.startswith("dec_blocks2.") for k in state):
        state.update({"dec_blocks2." + k[len("dec_blocks."):]: v for k, v in list(state.items())
                      if k.startswith("dec_blocks.")})
    for head in ("downstream_head1", "downstream_head2"):
        for i in range(4):
            a = f"{head}.dpt.scratch.layer{i + 1}_rn.weight"
            b = f"{head}.dpt.scratch.layer_rn.{i}.weight"
            if a in state and b not in state:
                state[b] = state[a]
            elif b in state and a not in state:
                state[a] = state[b]
    return state


def load_dust3r(path: str | os.PathLike, device="cpu", allow_pickle: bool = False) -> DUSt3R:
    """Build DUSt3R from a checkpoint and load its weights (strict).

    path: the official ``.pth``; a ``.safetensors`` file (its ``config.json`` next to it gives the
    model args, else the ViT-L 512 DPT defaults); or a folder holding ``model.safetensors``.
    Missing ``dec_blocks2`` weights are copied from ``dec_blocks`` (as DUSt3R does). The returned
    model is in eval mode on ``device``.

    Safety: ``.pth`` files are read with ``torch.load(weights_only=True)``, which only rebuilds
    tensors and plain containers; the one extra class allowed is ``argparse.Namespace`` (the
    official file stores its training options in one: strings and numbers). The model is built
    from ``args.model`` by parsing the constructor call with ``ast`` (literals only), never by
    ``eval``. A file that needs any other class is refused with an error; ``allow_pickle=True``
    (full unpickling, which can run arbitrary code) is for files you trust.
    """
    if path is None or not os.path.exists(path):
        raise FileNotFoundError(f"DUSt3R checkpoint not found: {path!r}. {_HOW_TO_GET}")
    path = os.fspath(path)
    if os.path.isdir(path):
        path = os.path.join(path, "model.safetensors")
        if not os.path.exists(path):
            raise FileNotFoundError(f"no model.safetensors in the folder. {_HOW_TO_GET}")
    kwargs: dict = {}
    if path.endswith(".safetensors"):
        from safetensors.torch import load_file
        state = load_file(path)
        cfg = os.path.join(os.path.dirname(path), "config.json")
        if os.path.exists(cfg):
            with open(cfg) as f:
                kwargs = _config_kwargs(json.load(f))
    else:
        ckpt = _load_pth(path, allow_pickle)
        if not isinstance(ckpt, dict) or "model" not in ckpt:
            raise ValueError(f"{path}: expected a dict with a 'model' state_dict")
        state = ckpt["model"]
        model_str = getattr(ckpt.get("args"), "model", None)
        if model_str:
            kwargs = parse_model_string(model_str)
    state = _complete_state(state)
    with torch.device("meta"):
        model = DUSt3R(**kwargs)
    model.load_state_dict(state, strict=True, assign=True)
    return model.to(device).eval()
