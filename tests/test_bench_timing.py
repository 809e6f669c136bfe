"""bench.timing: the wall-clock helpers, the profiler printout and the --amp autocast the bench
scripts share."""
import pathlib
import re
import warnings

import pytest
import torch

from bench.timing import (autocast, median_p90, print_host_profile, print_profile, print_syncs,
                          RangeTime, range_times, times_ms)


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


def test_print_profile_sums_named_ranges(capsys):
    x = torch.arange(1000.0)

    def twice():
        for _ in range(2):
            with torch.profiler.record_function("step doubling"):
                (x * 2).sum()
    print_profile(twice, "cpu", 3, "call", ranges=("step ", "other"))
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith("step doubling:"))
    # each range runs a mul and a sum (the sum's own ops inside it are not top-level)
    assert line.endswith("in 2 calls, 4 torch ops per call") and float(line.split()[3]) > 0  # host ms


def test_range_times_charges_each_range_its_span_the_kernels_launched_and_the_ops_begun_in_it():
    # a trace of two ranges on host thread 1 (one nested in the other) and one on thread 2: a
    # kernel counts where its launch ran (a runtime or, as Warp's, a driver-API launch), a launch
    # outside every range or of another prefix counts nowhere; an op counts in a range it began in
    # unless it runs inside another op begun there
    def launch(cat, tid, ts, correlation):
        return {"cat": cat, "tid": tid, "ts": ts, "dur": 1, "args": {"correlation": correlation}}

    def kernel(correlation, dur):
        return {"cat": "kernel", "tid": 7, "ts": 1000 + correlation, "dur": dur,
                "args": {"correlation": correlation}}

    def span(name, tid, ts, dur, cat="user_annotation"):
        return {"cat": cat, "name": name, "tid": tid, "ts": ts, "dur": dur}
    events = [span("conv a", 1, 0, 100), span("conv b", 1, 10, 20), span("conv a", 2, 0, 100),
              span("other", 1, 0, 100),
              launch("cuda_runtime", 1, 5, 1), launch("cuda_driver", 1, 15, 2),
              launch("cuda_runtime", 1, 150, 3), launch("cuda_driver", 2, 50, 4),
              kernel(1, 1000), kernel(2, 2000), kernel(3, 4000), kernel(4, 8000),
              {"cat": "gpu_user_annotation", "name": "conv a", "tid": 7, "ts": 0, "dur": 1e6},
              span("aten::add", 1, 2, 3, "cpu_op"),
              span("Function", 1, 8, 30, "cpu_op"),  # an op around conv b (as an autograd Function)
              span("aten::mm", 1, 12, 6, "cpu_op"), span("aten::empty", 1, 13, 1, "cpu_op"),  # in the mm
              span("aten::sum", 2, 60, 5, "cpu_op"), span("aten::copy_", 1, 200, 5, "cpu_op")]
    assert range_times(events, "conv ") == {"conv a": RangeTime(0.2, 1.0 + 2.0 + 8.0, 2, 3, 3),
                                            "conv b": RangeTime(0.02, 2.0, 1, 1, 1)}
    assert set(range_times(events, ("conv b", "other"))) == {"conv b", "other"}


def _host_profiled_work(n):
    total = 0
    for i in range(n):  # a loop of its own (a generator's time would be the generator's)
        total += i * i
    return total


def test_print_host_profile_lists_the_calls_per_call(capsys):
    calls = []
    wall = print_host_profile(lambda: calls.append(_host_profiled_work(20_000)), "cpu", 3, "work")
    out = capsys.readouterr().out
    assert len(calls) == 4 and wall > 0  # one unprofiled warm-up call, three profiled
    assert "host profile, 3 x work under cProfile:" in out
    # the helper ran once per call: a count of 1, and it shows in both tables
    rows = [l for l in out.splitlines() if l.endswith("_host_profiled_work")]
    assert len(rows) == 2 and all(r.split()[0] == "1" and float(r.split()[1]) > 0 for r in rows)


def test_print_syncs_counts_only_the_wait_warnings(capsys, monkeypatch):
    # the warnings torch 2.11 gives on an H100: the debug mode's notice on its first use, then one
    # per host wait with where it was triggered
    def set_mode(mode):
        if mode == "warn":
            warnings.warn("Synchronization debug mode is a prototype feature and does not yet "
                          "detect all synchronizing operations")
    monkeypatch.setattr(torch.cuda, "set_sync_debug_mode", set_mode)

    def waits_once():
        warnings.warn("called a synchronizing CUDA operation (Triggered internally at "
                      "/pytorch/c10/cuda/CUDAFunctions.cpp:162.)")
    print_syncs(waits_once, "wait")
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "host synchronisations in one wait: 1"
    assert out[1].split()[0] == "1" and out[1].endswith("test_bench_timing.py:" + str(
        waits_once.__code__.co_firstlineno + 1))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_print_syncs_counts_the_lines_that_wait(capsys):
    x = torch.arange(10.0, device="cuda")

    def read_back_twice():
        for _ in range(2):
            x.sum().item()  # this line waits for the device, twice
    print_syncs(read_back_twice, "double read-back")
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "host synchronisations in one double read-back: 2"
    assert out[1].split()[0] == "2" and out[1].endswith("test_bench_timing.py:" + str(
        read_back_twice.__code__.co_firstlineno + 2))


def test_row_gather_bench_prints_every_way(capsys):
    """bench.row_gather: a row per size, channel count and dtype with the five ways' times; the
    Warp kernel's word types and the layouts it serves are restored afterwards."""
    from bench.row_gather import main
    from kernels.sparse import functional, rows
    words, layouts = rows._WORDS, dict(functional.WARP_GATHER_LAYOUTS)
    main(["--devices", "cpu", "--sizes", "2000", "--channels", "8", "--dtypes", "float16", "float32",
          "--repeats", "1"])
    assert rows._WORDS is words and functional.WARP_GATHER_LAYOUTS == layouts
    table = [l for l in capsys.readouterr().out.splitlines() if l.startswith("| |")]
    assert len(table) == 2 and all(len(l.split("|")) == 12 for l in table)


def test_host_overhead_bench_prints_both_rows_with_ratios(capsys):
    """bench.host_overhead: every step runs, ours and the way before, with a ratio (no timing
    assertion: speed is read from its printout; the large GEMM row is CUDA's only)."""
    import kernels.sparse.functional as spf
    from bench.host_overhead import main
    padded, gather = spf.PADDED_MAX_ELEMENTS, spf.GATHER_MIN_FILL
    try:
        main(["--device", "cpu", "--calls", "2", "--repeats", "1", "--config", "synthetic_small"])
    finally:  # the bench sets the layout limits for its device
        spf.PADDED_MAX_ELEMENTS, spf.GATHER_MIN_FILL = padded, gather
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ") and "x |" in line]
    assert [r.split(" | ")[0] for r in rows] == ["| conv block (129 voxels, padded layout)",
                                                 "| mode check (synthetic_small, 111 modules)",
                                                 "| GEMM + bias + ReLU, 129 x 216 @ 216 x 8"]


def test_model_forward_counts_the_cuda_path_on_cpu(capsys):
    """bench.model_forward --choices-of cuda --ops: the CUDA layout tables and map builders run on
    the CPU for one predict, whose torch ops, Warp launches and host read-backs are counted (the
    CPU's own map builders launch more look-ups); the CPU's choices are back afterwards."""
    from bench.model_forward import main
    from kernels.sparse import functional, kmap
    before = (dict(functional.PADDED_MAX_ELEMENTS), dict(kmap.HALF_LOOKUP))

    kinds = ("torch ops", "Warp launches", "host read-backs")

    def counts(*choices):
        main(["--config", "synthetic_small", "--points", "3000", "--repeats", "1", *choices, "--ops"])
        found, phases = {}, {}
        for line in capsys.readouterr().out.splitlines():
            for kind in kinds:
                if line.startswith(f"{kind} in one predict"):
                    found[kind] = int(line.split(":")[1].split(";")[0])
                elif line.startswith(kind) and len(line.split()) == len(kind.split()) + 4:
                    phases[kind] = dict(zip(("voxelize", "maps", "forward", "decoding"),
                                            map(int, line.split()[-4:])))
        assert set(found) == set(phases) == set(kinds)
        for kind in kinds:  # the phase table splits the totals
            assert sum(phases[kind].values()) == found[kind]
        return found, phases

    (cuda_path, cuda_phases), (cpu_path, _) = counts("--choices-of", "cuda"), counts()
    assert (functional.PADDED_MAX_ELEMENTS, kmap.HALF_LOOKUP) == before
    assert cuda_path["torch ops"] > cuda_path["Warp launches"] > 0 and cuda_path["host read-backs"] > 0
    assert cpu_path["Warp launches"] > cuda_path["Warp launches"]
    # with the maps built first (the plan of the run before), the forward never waits for the GPU;
    # without the plan it waits where the maps are built
    assert cuda_phases["host read-backs"]["forward"] == 0 < cuda_phases["host read-backs"]["maps"]
    assert cuda_phases["torch ops"]["forward"] > 0
    _, unplanned = counts("--choices-of", "cuda", "--no-plan")
    assert unplanned["host read-backs"]["maps"] == 0
    assert unplanned["host read-backs"]["forward"] == cuda_phases["host read-backs"]["maps"]


@pytest.mark.parametrize("amp", [None, "fp16"])
def test_model_forward_conv_arithmetic(capsys, amp):
    """bench.model_forward --convs: one row per conv of the network, totals that add up, layouts
    that never compute less than the pairs that exist; training layouts of a two-scene batch; in
    fp16 with CUDA's layout choices the mma kernels' multiplies of the gather layout's 64-channel
    convs."""
    from bench.model_forward import main
    main(["--config", "synthetic_small", "--points", "3000", "--repeats", "1", "--convs", "2",
          "--train-layouts"] + (["--amp", amp, "--choices-of", "cuda"] if amp else []))
    out = capsys.readouterr().out.splitlines()
    start = next(i for i, line in enumerate(out) if line.startswith("layout"))
    rows = [line.split() for line in out[start + 1:] if line.split()[0] in ("pairs", "padded", "gather")
            and ":" not in line]
    total = next(line for line in out if line.startswith("all:"))
    assert int(total.split()[1]) == len(rows) > 10
    assert "over 2 scene(s)" in out[start - 1] and "training layouts" in out[start - 1]
    for row in rows:
        assert float(row[7]) >= float(row[6]) >= 0  # computed >= GFLOP of existing pairs
        assert row[9] == "-" or float(row[9]) >= float(row[6])  # the mma kernels' multiplies, too
    on_mma = [r for r in rows if r[9] != "-"]
    assert bool(on_mma) == (amp == "fp16") and all(r[0] == "gather" for r in on_mma)
    assert ("GFLOP on the mma kernels" in total) == (amp == "fp16")
    # rows print 2 decimals, the total 1
    assert abs(sum(float(r[6]) for r in rows) - float(total.split()[3])) <= 0.005 * len(rows) + 0.05


def test_model_forward_times_every_layout_of_each_conv(capsys):
    """bench.model_forward --time-layouts: per conv a time in each layout it can run in (a 1x1
    stride-1 conv's, the identity map, only on the pairs), the tables' choice marked once, and totals where the
    fastest layouts never sum to more than the chosen ones."""
    from bench.model_forward import main
    main(["--config", "synthetic_small", "--points", "1500", "--repeats", "1", "--convs", "1",
          "--train-layouts", "--time-layouts"])
    out = capsys.readouterr().out.splitlines()
    start = next(i for i, line in enumerate(out) if line.startswith("ms per conv"))
    assert "forward + backward" in out[start]
    rows = [line for line in out[start + 2:] if line.split()[0] in ("sub", "strided", "generative")]
    assert len(rows) > 10
    for row in rows:
        cells = row.split()[6:]
        assert row.count("*") == 1
        kind, k = row.split()[0], int(row.split()[3])
        assert cells.count("-") == (2 if (kind, k) == ("sub", 1) else 0)
        for cell in cells:
            if cell != "-":
                run, build = cell.rstrip("*").split("+")
                assert float(run) > 0 and float(build) >= 0
    total = next(line for line in out if line.startswith(f"all {len(rows)} convs:"))
    chosen, best = (float(total.split()[i]) for i in (3, 9))
    assert 0 < best <= chosen


def test_autocast_follows_the_amp_name():
    with autocast("bf16", "cpu"):
        assert torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16
    with autocast(None, "cpu"):
        assert not torch.is_autocast_enabled("cpu")


def test_mma_bench_loads_another_version_of_the_kernels_beside_these(tmp_path):
    # --against imports another copy of kernels/sparse/mma_conv.py inside kernels.sparse, so that
    # both versions' kernels exist side by side in one process (only defined there, not run: CPU)
    from bench import mma_conv as bench_mma
    from kernels.sparse import mma_conv
    copy = tmp_path / "mma_conv_before.py"
    copy.write_text(pathlib.Path(mma_conv.__file__).read_text())
    other = bench_mma.load_module(str(copy))
    assert other is not mma_conv and other.__name__.startswith("kernels.sparse.")
    assert other.gather_gemm is not mma_conv.gather_gemm
    assert other.CHANNEL_MULTIPLE == mma_conv.CHANNEL_MULTIPLE
    with pytest.raises(SystemExit):
        bench_mma.load_module(str(tmp_path / "missing.txt"))


def test_model_speed_times_the_training_steps_phases(capsys, monkeypatch):
    """bench.model_speed --phases: the collate, the collate with our maps and the step on a
    collated batch (ours with its maps built in it and built before) each get a row with our times (CPU: no spconv peer); no timing assertion.
    --mma-min-blocks-per-sm sets the mma kernels' grid rule (CUDA-only kernels: unused here)."""
    from bench.model_speed import main
    from kernels.sparse import mma_conv
    monkeypatch.setattr(mma_conv, "MIN_BLOCKS_PER_SM", mma_conv.MIN_BLOCKS_PER_SM)  # restored after
    main(["--device", "cpu", "--config", "synthetic_small", "--points", "2000", "--batch", "2",
          "--repeats", "1", "--phases", "--mma-min-blocks-per-sm", "0"])
    assert mma_conv.MIN_BLOCKS_PER_SM == 0
    rows = {line.split(" | ")[0][2:]: line.split(" | ")[1:] for line in capsys.readouterr().out.splitlines()
            if line.startswith("| phase: ")}
    assert list(rows) == ["phase: collate (voxelize), batch 2", "phase: collate + our kernel maps, batch 2",
                          "phase: step on a collated batch (ours: maps built in it), batch 2",
                          "phase: step on a collated batch (ours: maps built before), batch 2"]
    for median, p90, peer, ratio in rows.values():
        assert 0 < float(median) <= float(p90) and peer == "-" and ratio == "- |"


def test_model_speed_profile_names_each_conv_and_map_builder(capsys):
    """bench.model_speed --profile: our convs' ranges are named by layout, direction, map sizes
    and channels, the kernel maps' builders and derivations, the collate, a predict's network and
    decoding by what they do, each with its host time and calls (CPU: no device time; no timing
    assertion); the wrapped functions are restored afterwards."""
    from bench.model_speed import main
    from kernels.sparse import functional, kmap
    from kernels.sparse.tensor import CoordinateManager
    from tun3d.model import tun3d as tun3d_module
    before = (dict(functional._LAYOUT_FUNCTIONS), CoordinateManager.strided_map, kmap.read_counts,
              tun3d_module.collate, tun3d_module.TUN3D._run)
    main(["--device", "cpu", "--config", "synthetic_small", "--points", "2000", "--batch", "2",
          "--repeats", "1", "--profile", "1"])
    out = capsys.readouterr().out
    assert "torch profiler, 1 x predict (ours):" in out
    assert "torch profiler, 1 x train step with TUN3D losses (ours):" in out
    spans = [line for line in out.splitlines()
             if line.startswith(("conv ", "maps ", "collate", "network", "decode "))]
    names = {line.split(":")[0] for line in spans}
    assert any(re.fullmatch(r"conv \w+ forward \d+>\d+ K27 3>\d+", name) for name in names)  # the stem
    assert any(re.fullmatch(r"conv \w+ backward \d+>\d+ K\d+ \d+>\d+", name) for name in names)
    assert {"maps submanifold_map", "maps strided_map", "maps downsample", "maps table",
            "maps read counts", "collate", "network", "decode detections", "decode walls"} <= names
    assert all(re.search(r": host \d+\.\d\d ms in [1-9]\d* calls, \d+ torch ops per ", line)
               for line in spans)
    assert (dict(functional._LAYOUT_FUNCTIONS), CoordinateManager.strided_map, kmap.read_counts,
            tun3d_module.collate, tun3d_module.TUN3D._run) == before


# ptxas -v's report of one kernel (CUDA 13), as bench.kernel_resources reads it
_PTXAS_REPORT = """ptxas info    : 0 bytes gmem, 3008 bytes cmem[3]
ptxas info    : Compiling entry function 'gather_gemm_cuda_kernel_forward' for 'sm_90'
ptxas info    : Function properties for gather_gemm_cuda_kernel_forward
    0 bytes stack frame, 8 bytes spill stores, 12 bytes spill loads
ptxas info    : Used 128 registers, used 1 barriers, 42496 bytes smem, 472 bytes cmem[0]
"""


def test_kernel_resources_reads_ptxas_and_counts_blocks_per_sm():
    from bench import kernel_resources as kr
    usage = kr.parse_usage(_PTXAS_REPORT)
    assert usage == {"registers": 128, "spill_stores": 8, "spill_loads": 12, "shared": 42496}
    # 128 registers x 256 threads: half the SM's 64K; 42496 + 1024 bytes: 5 blocks in 228 KiB
    assert kr.blocks_per_sm(usage, threads=256) == (2, 5)
    assert kr.blocks_per_sm(dict(usage, shared=1536), 81920, threads=256) == (2, 2)  # dynamic too
    assert kr.blocks_per_sm(dict(usage, registers=129), threads=256) == (1, 5)  # 136 a thread, allocated
    with pytest.raises(ValueError, match="no resource usage"):
        kr.parse_usage("ptxas fatal   : Unsupported .version 9.4; current version is '9.0'")
    ptx = "//\n.version 9.4\n.target sm_80\nret;\n\0"
    assert kr.readable_ptx(ptx) == "//\n.version 9.4\n.target sm_80\nret;\n"
    assert kr.readable_ptx(ptx, "9.0").splitlines()[1] == ".version 9.0"
    cu = "static CUDA_CALLABLE void weight_grad_block_f16_TA64_TB64_MI2_NJ2_ROWS64_0(wp::array_t<wp::float16> a"
    assert kr.kernel_label(cu) == "weight_grad_block_f16_TA64_TB64_MI2_NJ2_ROWS64_0"


def test_step_ab_alternates_a_switch_and_restores_it(capsys):
    """bench.step_ab: one table row per round and setting, each with our three step times (CPU:
    no device time), the switch (here a dict entry) back to its value afterwards; no timing
    assertion. Bad switches are refused with what is wrong."""
    from bench import step_ab
    from kernels.sparse import functional
    before = dict(functional.MMA_GATHER)
    step_ab.main(["--switch", "kernels.sparse.functional.MMA_GATHER[cpu]=True,False", "--device", "cpu",
                  "--config", "synthetic_small", "--batch", "2", "--points", "2000", "--repeats", "1",
                  "--rounds", "2"])
    assert functional.MMA_GATHER == before
    rows = [line.split(" | ") for line in capsys.readouterr().out.splitlines()
            if line.startswith("| ") and not line.startswith("| round")]
    assert [(r[0], r[1]) for r in rows] == [("| 0", "True"), ("| 0", "False"), ("| 1", "True"), ("| 1", "False")]
    for row in rows:
        assert all(float(cell.split(" (p90 ")[0]) > 0 for cell in row[2:5]) and row[5] == "- |"
    for text, message in (("kernels.sparse.mma_conv.MIN_BLOCKS_PER_SM=1", "two values or more"),
                          ("kernels.sparse.mma_conv.NOPE=1,2", "has no attribute NOPE"),
                          ("kernels.sparse.mma_conv.MIN_BLOCKS_PER_SM[a]=1,2", "needs a dict"),
                          ("kernels.sparse.mma_conv.MIN_BLOCKS_PER_SM=x,y", "Python literals")):
        with pytest.raises(ValueError, match=message):
            step_ab.parse_switch(text)
