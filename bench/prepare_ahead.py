"""Training steps with each batch prepared ahead on a background thread against steps that prepare
their own batch: what ``training.run.prepared_batches`` saves a step.

    python -m bench.prepare_ahead [--device cuda] [--config scannet] [--batch 16] [--steps 8]
                                  [--rounds 2] [--switch-intervals S ...]

Both run ``training.run.train_step`` (TUN3D losses, bf16 autocast on CUDA, gradients clipped,
fused AdamW, each step's values read back once the next is queued) over the same ``--steps``
batches of generated scenes held on the host (as the loader hands them over): "in the step"
collates and builds the kernel maps inside each step, "ahead" gets ``(scenes, batch)`` from
``prepared_batches``, which prepares the next batch (``TUN3D.prepare``) while the step runs (on
CUDA on its own stream). The two alternate per round after one warm-up pass each; reported are
the median and p90 ms per step (the wall time of the pass over the batches divided by the steps,
per pass), on CUDA the peak memory of the warm-up pass, and the ratio.
"""
from __future__ import annotations

import argparse
import sys
import time

import torch

from bench.timing import median_p90
from training.run import build_optimizer, prepared_batches, train_step
from tun3d.data.synthetic import generate_scene
from tun3d.model import TUN3D
from tun3d.model.configs import CONFIG_NAMES


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.prepare_ahead", description=__doc__.splitlines()[0],
                                epilog="\n".join(__doc__.splitlines()[2:]),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--config", default="scannet", choices=CONFIG_NAMES)
    p.add_argument("--batch", type=int, default=16, help="scenes per step (default 16)")
    p.add_argument("--points", type=int, default=100_000, help="points per generated scene")
    p.add_argument("--steps", type=int, default=8, help="batches per pass (default 8)")
    p.add_argument("--rounds", type=int, default=2, help="timed passes per way (default 2)")
    p.add_argument("--switch-intervals", type=float, nargs="*", default=[], metavar="S",
                   help="also time the ahead way under these sys.setswitchinterval values "
                        "(seconds; how long a thread holds the GIL while the other waits for it)")
    args = p.parse_args(argv)
    if min(args.batch, args.steps, args.rounds) < 1 or args.points < 100:
        p.error("--batch, --steps and --rounds must be positive and --points at least 100")
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: no CUDA device here")

    distinct = [generate_scene(s, max_points=args.points) for s in range(min(args.batch * args.steps, 8))]
    for scene in distinct:
        scene["points"] = torch.as_tensor(scene["points"])  # as the loader's workers hand them over
    batches = [[distinct[(i * args.batch + j) % len(distinct)] for j in range(args.batch)]
               for i in range(args.steps)]
    model = TUN3D.from_config(args.config).to(device).train()
    optimizer = build_optimizer(model.parameters(), 1e-4, 1e-4)
    use_amp = device.type == "cuda"

    def steps(inputs):
        """``train_step`` on each input, each step's values read back once the next is queued
        (as the training loop reads them)."""
        queued = None
        for x in inputs:
            values = train_step(model, optimizer, x, use_amp, 10.0)
            if queued is not None:
                queued.read()
            queued = values
        queued.read()

    def in_the_step():
        steps(batches)

    def ahead():
        steps(batch for _, batch in prepared_batches(batches, model.prepare, device))

    def under_interval(interval):
        def run():
            default = sys.getswitchinterval()
            sys.setswitchinterval(interval)
            try:
                ahead()
            finally:
                sys.setswitchinterval(default)
        return run

    ways = {"in the step": in_the_step, "ahead": ahead}
    ways.update({f"ahead, switch interval {i * 1e3:g} ms": under_interval(i) for i in args.switch_intervals})
    per_step = {name: [] for name in ways}
    peak_mib = {}
    for name, run in ways.items():  # warm-up (compiles, the allocator's pools, the maps' plan)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        run()
        if device.type == "cuda":
            peak_mib[name] = torch.cuda.max_memory_allocated(device) / 2**20
    for _ in range(args.rounds):
        for name, run in ways.items():
            started = time.perf_counter()
            run()
            per_step[name].append((time.perf_counter() - started) * 1e3 / args.steps)
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({torch.get_num_threads()} threads)"
    print(f"{card}, {args.config}, {args.steps} steps of {args.batch} x {args.points} points "
          f"({'bf16' if use_amp else 'fp32'}), {args.rounds} passes each")
    print("| batch prepared | ms per step, median | p90 | peak memory (MiB) |\n|---|---|---|---|")
    for name, times in per_step.items():
        peak = f"{peak_mib[name]:.0f}" if name in peak_mib else "-"
        print(f"| {name} | {median_p90(times)[0]:.2f} | {median_p90(times)[1]:.2f} | {peak} |")
    ratio = median_p90(per_step["in the step"])[0] / median_p90(per_step["ahead"])[0]
    print(f"in the step / ahead: {ratio:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
