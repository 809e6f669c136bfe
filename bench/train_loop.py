"""The training loop's step time with its DataLoader workers running, against the same kind of
steps on batches loaded beforehand with no workers: what the loader's work costs the training
process.

    python -m bench.train_loop [--device cuda] [--workers 12] [--steps 80] [--batch 16]
                               [--main-threads N] [--worker-nice N]

The run uses ``training.run``'s own loader, step and batch prepares (``build_loaders``,
``train_step``, ``prepared_batches`` where ``PREPARE_AHEAD`` has it: on GPUs) on a
generated synthetic tree of ``--scenes`` rooms (made once under ``--root``), repeated so that an
epoch has about ``--steps`` steps. First one epoch straight from the loader, timed per step: the
steps of its last ``workers x prefetch`` batches run after the workers have made everything and are
reported apart. Then ``--preloaded`` steps on batches of the same epoch order loaded in this process
before timing (no worker runs). Reports median and p90 ms per step, the ratio to the preloaded steps
and, per step, the training process's minor page faults, involuntary context switches (it was
preempted) and CPU time (all its threads), and the cgroup's CPU throttling over each phase.
"""
from __future__ import annotations

import argparse
import math
import os
import resource
import statistics
import time

import torch

import training.run as training_run
from bench.timing import median_p90
from training.run import (Dist, build_loaders, data_roots, limit_host_threads, parse_args,
                          prepared_batches, set_epoch, shared_points, train_step)
from tun3d.model import TUN3D


def process_counters() -> tuple:
    """(minor page faults, involuntary context switches, CPU ms of all threads) of this process."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_minflt, usage.ru_nivcsw, (usage.ru_utime + usage.ru_stime) * 1e3


def cgroup_file(name: str) -> str | None:
    """Text of this process's cgroup (v2) file ``name`` (e.g. ``cpu.max``); None without one."""
    try:
        with open(os.path.join("/sys/fs/cgroup", name)) as f:
            return f.read()
    except OSError:
        return None


def cgroup_throttled_ms() -> float | None:
    """CPU time this process's cgroup has been throttled so far (ms); None without one."""
    text = cgroup_file("cpu.stat")
    if text is None:
        return None
    try:
        return int(dict(line.split() for line in text.splitlines())["throttled_usec"]) / 1e3
    except (KeyError, ValueError):
        return None


def timed_steps(model, optimizer, batches, use_amp) -> list:
    """Per step over ``batches``, taken as ``training.run``'s loop takes them (each prepared
    during the step before where ``PREPARE_AHEAD`` says so), from the batch's arrival to the
    step's read-back: (wall ms, page faults, involuntary context switches, CPU ms) of this
    process."""
    device = next(model.parameters()).device
    items = (prepared_batches(batches, model.prepare, device)
             if training_run.PREPARE_AHEAD.get(device.type, False) else ((s, s) for s in batches))
    steps = []
    for _, batch in items:
        before, start = process_counters(), time.perf_counter()
        # read back at once, so that each step's counters are its own (the loop reads a step's
        # values once the next is queued)
        train_step(model, optimizer, batch, use_amp, clip=10.0).read()
        wall = (time.perf_counter() - start) * 1e3
        steps.append((wall, *(b - a for a, b in zip(before, process_counters()))))
    return steps


def throttled_during(fn):
    """``fn()`` and the cgroup's CPU throttling (ms) while it ran (None without a cgroup)."""
    start = cgroup_throttled_ms()
    result = fn()
    end = cgroup_throttled_ms()
    return result, (end - start if start is not None and end is not None else None)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--config", default="synthetic_small")
    p.add_argument("--scenes", type=int, default=160, help="generated rooms (repeated to fill --steps)")
    p.add_argument("--points", type=int, default=100_000, help="points per room")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=80, help="steps per epoch, about")
    p.add_argument("--preloaded", type=int, default=24, help="steps on batches loaded beforehand")
    p.add_argument("--workers", type=int, default=12)
    p.add_argument("--main-threads", type=int, default=None,
                   help="torch intra-op threads of the training process (default: training.run's, "
                        "GPU_TRAINING_THREADS on a GPU, torch's on the CPU)")
    p.add_argument("--worker-nice", type=int, default=None,
                   help="niceness added to the workers (default: training.run's LOADER_WORKER_NICENESS)")
    p.add_argument("--no-amp", action="store_true")
    p.add_argument("--warmup", type=int, default=3, help="untimed first steps (kernel compilation)")
    p.add_argument("--root", default="/tmp/bench-train-loop", help="where the synthetic tree is made")
    args = p.parse_args()
    if min(args.scenes, args.batch, args.steps, args.preloaded, args.warmup + 1) < 1 or args.workers < 0:
        raise SystemExit("error: --scenes, --batch, --steps, --preloaded must be >= 1, "
                         "--workers and --warmup >= 0")
    if args.main_threads:
        torch.set_num_threads(args.main_threads)
    else:
        limit_host_threads(torch.device(args.device))  # what training.run does
    if args.worker_nice is not None:
        training_run.LOADER_WORKER_NICENESS = args.worker_nice
    repeat = max(1, math.ceil(args.steps * args.batch / args.scenes))
    run_args = parse_args(["synthetic", "--config", args.config, "--device", args.device,
                           "--synthetic-train", str(args.scenes), "--synthetic-val", "1",
                           "--synthetic-points", str(args.points), "--batch-size", str(args.batch),
                           "--workers", str(args.workers), "--repeat", str(repeat), "--out", args.root])
    dist = Dist(run_args.device)
    loader, sampler, train_sets, _ = build_loaders(run_args, data_roots(run_args, args.root), dist)
    model = TUN3D.from_config(args.config).to(dist.device).train()
    optimizer = training_run.build_optimizer(model.parameters(), 1e-4, 1e-4)
    use_amp = dist.device.type == "cuda" and not args.no_amp

    set_epoch(loader, sampler, train_sets, 0)
    batches = iter(loader)
    timed_steps(model, optimizer, [next(batches) for _ in range(args.warmup)], use_amp)
    set_epoch(loader, sampler, train_sets, 1)  # a fresh epoch: the workers produce during it
    streamed, streamed_throttle = throttled_during(lambda: timed_steps(model, optimizer, loader, use_amp))
    window = min(len(streamed), args.workers * (loader.prefetch_factor or 0))
    producing, drained = streamed[:len(streamed) - window], streamed[len(streamed) - window:]
    order = list(sampler)[:args.preloaded * args.batch]
    preloaded = [shared_points([loader.dataset[i] for i in order[k:k + args.batch]])
                 for k in range(0, len(order), args.batch)]
    idle, idle_throttle = throttled_during(lambda: timed_steps(model, optimizer, preloaded, use_amp))

    card = torch.cuda.get_device_name(dist.device) if dist.device.type == "cuda" else "CPU"
    ahead = training_run.PREPARE_AHEAD.get(dist.device.type, False)
    print(f"{card}; batches prepared {'ahead' if ahead else 'in the step'}; "
          f"{args.workers} workers (niceness +{training_run.LOADER_WORKER_NICENESS}), training "
          f"process {torch.get_num_threads()} threads, batch {args.batch} x {args.points} points, "
          f"amp={use_amp}, {len(loader)} steps per epoch")
    quota = (cgroup_file("cpu.max") or "no cgroup v2").strip()
    print(f"{os.cpu_count()} CPUs, {len(os.sched_getaffinity(0))} in this process's affinity, "
          f"cgroup cpu.max: {quota}; cgroup throttling: {streamed_throttle} ms over the loader "
          f"epoch, {idle_throttle} ms over the preloaded steps")
    rows = [("loader, workers producing", producing), ("loader, workers done (last batches)", drained),
            ("preloaded batches, no workers", idle)]
    base = median_p90([step[0] for step in idle])[0]
    print("\n| steps | n | median (ms) | p90 (ms) | / preloaded | page faults | preempted | CPU ms |\n"
          "|---|---|---|---|---|---|---|---|")
    for name, steps in rows:
        if steps:
            med, p90 = median_p90([step[0] for step in steps])
            faults, preempted, cpu = (statistics.median(step[k] for step in steps) for k in (1, 2, 3))
            print(f"| {name} | {len(steps)} | {med:.1f} | {p90:.1f} | {med / base:.2f}x | {faults:.0f} "
                  f"| {preempted:.0f} | {cpu:.0f} |")
    print("(page faults, preempted = involuntary context switches, CPU ms of all the training "
          "process's threads: medians per step)")


if __name__ == "__main__":
    main()
