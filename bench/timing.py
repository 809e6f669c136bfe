"""Wall-clock timing shared by the bench scripts (CUDA work is synchronised around each call)."""
from __future__ import annotations

import statistics
import time

import numpy as np
import torch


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
