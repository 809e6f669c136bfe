"""DUSt3R pair inference and global alignment: throughput and peak memory.

    python -m bench.dust3r [--frames 10 45] [--scene-graph complete] [--batch-size 8]
                           [--align-iters 300] [--cpu-smoke]

GPU (default when CUDA is present): the full-size ViT-L/512 DPT model with random weights (no
checkpoint is needed for timing), 512x384 inputs, bf16 autocast (heads fp32, as DUSt3R).
Rows, per frame count N (pairs from ``make_pairs(N, scene_graph)``, symmetrised):
- ``infer_pairs``: ours, every image encoded once, pairs decoded in batches;
- ``per-pair (peer)``: DUSt3R's inference loop, ``model(view1, view2)`` on batches of pairs (both
  images re-encoded for every pair), same autocast and batch size;
- ``global_align``: MST init + ``--align-iters`` Adam steps on the inferred pointmaps.
Reported: wall seconds, pairs/s, peak allocated CUDA memory (GiB) per stage, and the speed ratio
ours / peer. ``--align-only``: no network, the alignment of synthetic pointmaps of the same shapes
(its memory and time depend on the shapes alone); without CUDA it runs at 512x384 on the CPU and
reports the process's peak RSS. ``--cpu-smoke``: the tiny model on 64x48 images,
4 frames, a few alignment steps (checks the script; CPU numbers mean little).
"""
from __future__ import annotations

import argparse
import resource
import time

import torch

from tun3d.recon.align import GlobalAligner
from tun3d.recon.dust3r import DUSt3R, infer_pairs
from tun3d.recon.images import make_pairs


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _stage(fn, device):
    """(result, seconds, peak GiB) of one call: CUDA peak allocated during it, or on CPU the
    process's peak RSS up to its end."""
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    _sync(device)
    t = time.perf_counter()
    out = fn()
    _sync(device)
    sec = time.perf_counter() - t
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device) / 2**30
    else:  # the process's peak resident memory so far (Linux reports KiB)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return out, sec, peak


@torch.no_grad()
def per_pair_peer(model, images, pairs, batch_size, device):
    """DUSt3R's loop: batches of pairs through the full forward (keeps outputs like ours)."""
    amp = device.type == "cuda"
    outs = []
    for s in range(0, len(pairs), batch_size):
        idx = torch.as_tensor(pairs[s:s + batch_size])
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=amp):
            p1, p2 = model(images[idx[:, 0]].to(device), images[idx[:, 1]].to(device))
        outs.append((p1["pts3d"], p1["conf"], p2["pts3d_in_other_view"], p2["conf"]))
    return outs


def synthetic_pointmaps(pairs, h: int, w: int, device) -> dict:
    """``infer_pairs``-shaped output for ``pairs`` without the network: every view sees the same
    tilted plane 1.5-3 m away (focal 0.5 w pixels), view j's map shifted 0.1 m in x per index step
    from view i's, confidences uniform in 1-6; on ``device``."""
    gen = torch.Generator().manual_seed(0)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                          indexing="ij")
    x, y = (u - w / 2) / (0.5 * w), (v - h / 2) / (0.5 * w)
    z = 2.0 / (1.0 - 0.3 * x)
    plane = torch.stack([x * z, y * z, z], -1)                                   # [H,W,3]
    pairs_t = torch.as_tensor(pairs, dtype=torch.int64)
    shift = (pairs_t[:, 1] - pairs_t[:, 0]).float()[:, None, None, None] * torch.tensor([0.1, 0, 0])
    n = len(pairs_t)
    return {"pairs": pairs_t,
            "pts3d_1": plane.expand(n, h, w, 3).to(device).contiguous(),
            "pts3d_2": (plane[None] + shift).to(device),
            "conf_1": (1 + 5 * torch.rand(n, h, w, generator=gen)).to(device),
            "conf_2": (1 + 5 * torch.rand(n, h, w, generator=gen)).to(device)}


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, nargs="+", default=[10])
    ap.add_argument("--scene-graph", default="complete")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--align-iters", type=int, default=300)
    ap.add_argument("--no-peer", action="store_true", help="skip the per-pair peer")
    ap.add_argument("--cpu-smoke", action="store_true", help="tiny model on CPU")
    ap.add_argument("--align-only", action="store_true",
                    help="skip the network: global alignment of synthetic pointmaps of the same shapes "
                         "(a tilted plane 1-3 m away seen from every view; memory and time depend only "
                         "on the shapes)")
    args = ap.parse_args()

    torch.manual_seed(0)
    device = torch.device("cuda" if torch.cuda.is_available() and not args.cpu_smoke else "cpu")
    # the tiny model on small images when asked, or when a CPU would have to run the full network
    smoke = args.cpu_smoke or (device.type == "cpu" and not args.align_only)
    h, w = (48, 64) if smoke else (384, 512)
    frames = [4] if smoke and args.frames == [10] else args.frames
    iters = min(args.align_iters, 20) if smoke else args.align_iters
    card = (torch.cuda.get_device_name(device) if device.type == "cuda"
            else f"CPU ({torch.get_num_threads()} threads)")
    if args.align_only:
        model = None
        print(f"# {card}, alignment only (synthetic pointmaps); input {w}x{h}; graph {args.scene_graph}")
    else:
        model = (DUSt3R.small() if smoke else DUSt3R()).to(device).eval()
        what = "tiny model (smoke)" if smoke else "ViT-L/512 DPT (random weights), bf16"
        n_params = sum(p.numel() for p in model.parameters()) / 1e6
        print(f"# {card}, {what}; {n_params:.1f} M parameters; input {w}x{h}; batch {args.batch_size}; "
              f"graph {args.scene_graph}")
    print(f"{'N':>4} {'pairs':>6} {'stage':<18} {'seconds':>9} {'pairs/s':>9} {'peak GiB':>9}")
    for n in frames:
        pairs = make_pairs(n, args.scene_graph)
        p = len(pairs)
        if args.align_only:
            pred = synthetic_pointmaps(pairs, h, w, device)
        else:
            images = torch.rand(n, 3, h, w) * 2 - 1
            # warm-up (kernels, autotuning) on a few pairs
            infer_pairs(model, images, pairs[:2], args.batch_size, device)
            pred, sec, peak = _stage(lambda: infer_pairs(model, images, pairs, args.batch_size,
                                                         device), device)
            print(f"{n:>4} {p:>6} {'infer_pairs':<18} {sec:>9.2f} {p / sec:>9.2f} {peak:>9.2f}")
            ours = p / sec
        if not args.no_peer and not args.align_only:
            _, sec, peak = _stage(lambda: per_pair_peer(model, images, pairs, args.batch_size,
                                                        device), device)
            print(f"{n:>4} {p:>6} {'per-pair (peer)':<18} {sec:>9.2f} {p / sec:>9.2f} "
                  f"{peak:>9.2f}")
            print(f"{'':>4} {'':>6} {'ratio ours/peer':<18} {ours / (p / sec):>9.2f}x")

        def align():
            ga = GlobalAligner(pred)
            ga.init_mst()
            loss = ga.optimize(niter=iters)
            return loss

        loss, sec, peak = _stage(align, device)
        print(f"{n:>4} {p:>6} {'global_align':<18} {sec:>9.2f} {'':>9} {peak:>9.2f}"
              f"   ({iters} iters, {1e3 * sec / max(iters, 1):.1f} ms/iter incl. init, "
              f"loss {'finite' if loss == loss and abs(loss) != float('inf') else 'NOT finite'})")
        del pred


if __name__ == "__main__":
    main()
