"""Wall-clock timing shared by the bench scripts (CUDA work is synchronised around each call), and
their ``--amp`` choice."""
from __future__ import annotations

import bisect
import collections
import json
import os
import statistics
import tempfile
import time
import warnings
from typing import NamedTuple

import numpy as np
import torch

# the bench scripts' ``--amp`` names -> autocast dtypes
AMP_DTYPES = {"fp16": torch.float16, "bf16": torch.bfloat16}
# how torch's sync debug mode's warning at each host wait begins (c10::cuda::warn_or_error_on_sync;
# torch appends where it was triggered); the mode's first use in a process also warns that it is a
# prototype "that does not yet detect all synchronizing operations", which is no wait
SYNC_WARNING = "called a synchronizing CUDA operation"


def autocast(amp: str | None, device_type: str):
    """``torch.autocast`` on ``device_type`` in ``AMP_DTYPES[amp]``; off where ``amp`` is None."""
    return torch.autocast(device_type, dtype=AMP_DTYPES.get(amp), enabled=amp is not None)


def times_ms(fn, device, repeats: int, warmup: int = 1) -> list:
    """Run ``fn`` ``warmup`` times untimed (JIT, caches, allocator), then ``repeats`` timed runs;
    returns their wall times in milliseconds."""
    device = torch.device(device)
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append((time.perf_counter() - start) * 1e3)
    return times


def median_p90(times: list) -> tuple:
    return statistics.median(times), float(np.percentile(times, 90))


def _kernels_ms(events) -> float:
    """The device time of a profile's kernels (``key_averages()``), ms: each kernel once, by its
    own event (an op's event repeats its kernels' time, a range's device-side twin spans the range
    on the device's timeline), as the profiler table's total does."""
    from torch.autograd import DeviceType
    return sum(e.self_device_time_total for e in events if e.device_type == DeviceType.CUDA
               and not getattr(e, "is_user_annotation", False)) / 1e3


def device_ms(fn, device, n: int) -> float:
    """CUDA: the device time of one call of ``fn`` (ms; the torch profiler over ``n`` calls)."""
    from torch.profiler import ProfilerActivity, profile
    torch.cuda.synchronize(device)
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(n):
            fn()
        torch.cuda.synchronize(device)
    return _kernels_ms(prof.key_averages()) / n


class RangeTime(NamedTuple):
    """What :func:`range_times` gives a range name, summed over its calls: host and device ms,
    calls, its outermost torch ops and its kernel launches."""
    host_ms: float
    device_ms: float
    calls: int
    ops: int
    launches: int


def _ops_by_thread(trace_events: list) -> dict:
    """host thread -> its torch ops (``cpu_op`` trace events) as sorted (start, -duration, end)."""
    ops = collections.defaultdict(list)
    for e in trace_events:
        if e.get("cat") == "cpu_op":
            ops[e["tid"]].append((e["ts"], -e["dur"], e["ts"] + e["dur"]))
    for spans in ops.values():
        spans.sort()
    return ops


def _outermost(ops: list, start: float, end: float) -> int:
    """How many of ``ops`` (sorted as :func:`_ops_by_thread` gives them) begin in [start, end]
    outside any other op that begins there."""
    count, covered = 0, float("-inf")
    for ts, _, op_end in ops[bisect.bisect_left(ops, (start,)):bisect.bisect_right(ops, (end, 1))]:
        if ts >= covered:
            count, covered = count + 1, op_end
    return count


def range_times(trace_events: list, prefixes: str | tuple) -> dict:
    """{name: :class:`RangeTime`} of the ``record_function`` ranges whose names start with
    ``prefixes`` (one or a tuple), from a chrome trace's ``traceEvents`` (``export_chrome_trace``),
    children included. Host: the ranges' spans on their host thread. Device: the kernels launched
    within those spans on that thread. Those launch-to-kernel links (``correlation``) take in
    Warp's driver-API launches (``cuLaunchKernel``), which the profiler's op tree charges to no op
    or range (a range's ``device_time_total`` misses them). Ops: the torch ops begun in the spans
    outside any other op begun there (what the range's Python called, e.g. inside an autograd
    Function's op), a measure of the host work there."""
    kernel_us = {e["args"]["correlation"]: e["dur"] for e in trace_events
                 if e.get("cat") == "kernel" and "correlation" in e.get("args", {})}
    launches = collections.defaultdict(list)  # host thread -> sorted [(launch time, kernel us)]
    for e in trace_events:
        if e.get("cat") in ("cuda_runtime", "cuda_driver"):
            kernel = kernel_us.get(e.get("args", {}).get("correlation"))
            if kernel is not None:
                launches[e["tid"]].append((e["ts"], kernel))
    for times in launches.values():
        times.sort()
    ops = _ops_by_thread(trace_events)
    spans = {}
    for e in trace_events:
        if e.get("cat") == "user_annotation" and e["name"].startswith(prefixes):
            end = e["ts"] + e["dur"]
            times = launches.get(e["tid"], [])
            first = bisect.bisect_left(times, (e["ts"], -1.0))
            last = bisect.bisect_right(times, (end, float("inf")))
            outermost = _outermost(ops.get(e["tid"], []), e["ts"], end)
            total = spans.get(e["name"], RangeTime(0.0, 0.0, 0, 0, 0))
            spans[e["name"]] = RangeTime(total.host_ms + e["dur"] / 1e3,
                                         total.device_ms + sum(k for _, k in times[first:last]) / 1e3,
                                         total.calls + 1, total.ops + outermost,
                                         total.launches + last - first)
    return spans


def _trace_events(prof) -> list:
    """A finished profile's chrome trace events (through a temporary file)."""
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "trace.json")
        prof.export_chrome_trace(path)
        with open(path) as f:
            return json.load(f)["traceEvents"]


def print_profile(fn, device, n: int, what: str, ranges: str | tuple | None = None) -> None:
    """Run ``fn`` ``n`` times under the torch profiler and print its top ops (by self device time
    on CUDA, else self CPU time), the device time and wall time per call, and the launch, copy and
    synchronisation calls per call. ``what`` names one call in the printout. ``ranges``: also the
    host time, on CUDA the device time and the launches (:func:`range_times`), the count and the
    outermost torch ops per call of the ``record_function`` ranges whose names start with it (one
    prefix or a tuple), children included, the ranges with the most time first: where a range's host time exceeds its device
    time, the device waited for the host there."""
    from torch.profiler import ProfilerActivity, profile
    device = torch.device(device)
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    with profile(activities=activities) as prof:
        for _ in range(n):
            fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
    wall_ms = (time.perf_counter() - start) * 1e3 / n
    events = prof.key_averages()
    sort = "self_device_time_total" if device.type == "cuda" else "self_cpu_time_total"
    print(f"\ntorch profiler, {n} x {what}:")
    print(events.table(sort_by=sort, row_limit=25))
    if device.type == "cuda":
        print(f"device time {_kernels_ms(events) / n:.2f} ms per {what} against {wall_ms:.2f} ms "
              "wall (profiled)")
    if ranges is not None:
        on_cuda = device.type == "cuda"
        spans = range_times(_trace_events(prof), ranges)
        for name, t in sorted(spans.items(), key=lambda kv: -max(kv[1].host_ms, kv[1].device_ms)):
            on_device = f", device {t.device_ms / n:.2f} ms" if on_cuda else ""
            launched = f", {t.launches / n:.0f} launches" if on_cuda else ""
            print(f"{name}: host {t.host_ms / n:.2f} ms{on_device} in {t.calls / n:.0f} calls, "
                  f"{t.ops / n:.0f} torch ops{launched} per {what}")
    calls = {e.key: e.count for e in events}
    for key in ("cudaLaunchKernel", "cuLaunchKernel", "cudaMemcpyAsync", "cudaStreamSynchronize",
                "cudaDeviceSynchronize"):
        if key in calls:
            print(f"{key}: {calls[key] / n:.0f} per {what}")


def print_host_profile(fn, device, n: int, what: str, top: int = 25) -> float:
    """Run ``fn`` once (caches built on first use, e.g. a kernel map's row orders), then ``n``
    times under cProfile, and print, per call, the functions with the most own and cumulative host
    time (ms) and their calls; returns the wall time per call (ms, profiled).
    On CUDA a function's time includes the host's waits for the device inside it (none where
    ``fn`` queues its work without reading anything back: then the printout is the host's cost
    of queueing it)."""
    import cProfile
    import pstats
    device = torch.device(device)
    profiler = cProfile.Profile()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    profiler.enable()
    for _ in range(n):
        fn()
    profiler.disable()
    host_ms = (time.perf_counter() - start) * 1e3 / n
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    wall_ms = (time.perf_counter() - start) * 1e3 / n
    stats = pstats.Stats(profiler).stats  # (file, line, name) -> (calls, ncalls, tottime, cumtime, _)
    print(f"\nhost profile, {n} x {what} under cProfile: {host_ms:.1f} ms of host time per call "
          f"until the last one returned, {wall_ms:.1f} ms until the device finished")
    for title, column in (("own", 2), ("cumulative", 3)):
        print(f"{'calls':>8} {title + ' ms':>14}  function (per {what})")
        for (file, line, name), row in sorted(stats.items(), key=lambda kv: -kv[1][column])[:top]:
            where = name if file == "~" else f"{file.split('site-packages/')[-1].split('main/')[-1]}:{line} {name}"
            print(f"{row[1] / n:8.0f} {1e3 * row[column] / n:14.2f}  {where}")
    return wall_ms


def print_syncs(fn, what: str) -> None:
    """Run ``fn`` once on CUDA under torch's sync debug mode and print each source line that made
    the host wait for the device, with its count. ``what`` names the call in the printout."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    lines = collections.Counter(f"{w.filename}:{w.lineno}" for w in caught
                                if SYNC_WARNING in str(w.message))
    print(f"host synchronisations in one {what}: {sum(lines.values())}")
    for line, count in lines.most_common():
        print(f"{count:5d}  {line}")
