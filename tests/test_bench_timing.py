"""bench.timing: the wall-clock helpers and the profiler printout the bench scripts share."""
import torch

from bench.timing import median_p90, print_profile, times_ms


def test_times_ms_runs_warmup_then_repeats():
    calls = []
    times = times_ms(lambda: calls.append(1), "cpu", repeats=4, warmup=2)
    assert len(calls) == 6 and len(times) == 4 and all(t >= 0 for t in times)
    med, p90 = median_p90([1.0, 2.0, 3.0, 4.0, 100.0])
    assert med == 3.0 and 4.0 < p90 < 100.0


def test_print_profile_names_the_call_and_its_ops(capsys):
    x = torch.arange(1000.0)
    print_profile(lambda: (x * 2).sum(), "cpu", 3, "doubling sum")
    out = capsys.readouterr().out
    assert "torch profiler, 3 x doubling sum:" in out
    assert "aten::mul" in out and "aten::sum" in out


def test_host_overhead_bench_prints_both_rows_with_ratios(capsys):
    """bench.host_overhead: both steps run, ours and the way before, with a ratio (no timing
    assertion: speed is read from its printout)."""
    import kernels.sparse.functional as spf
    from bench.host_overhead import main
    padded, gather = spf.PADDED_MAX_ELEMENTS, spf.GATHER_MIN_FILL
    try:
        main(["--device", "cpu", "--calls", "2", "--repeats", "1", "--config", "synthetic_small"])
    finally:  # the bench sets the layout limits for its device
        spf.PADDED_MAX_ELEMENTS, spf.GATHER_MIN_FILL = padded, gather
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ") and "x |" in line]
    assert [r.split(" | ")[0] for r in rows] == ["| conv block (129 voxels, padded layout)",
                                                 "| mode check (synthetic_small, 115 modules)"]
