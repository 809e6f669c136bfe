"""Forward time of the TUN3D network on one ~100k-point scene (CPU by default).

    python -m bench.model_forward [--config scannet] [--points 100000] [--repeats 3] [--device cpu]

Prints the parameter count and a table of median wall times (ms) per stage: voxelize (collate),
maps (every kernel map and coordinate set of the forward, built from the last forward's plan),
backbone, neck, heads (detection + layout), decoding (NMS), and the whole ``predict_batch``, with
its page faults (fresh memory the OS maps in; `--retain-freed-memory` keeps freed memory instead).
The scene is a synthetic room (``tun3d.data.synthetic.generate_scene``, 1 cm point spacing).
No peer runs here: the spconv peer (``bench/spconv_peer.py``) needs spconv, staged on the GPU box.
"""
from __future__ import annotations

import argparse
import contextlib
import resource
import statistics
import time

import torch

from bench.timing import AMP_DTYPES, autocast, print_host_profile, print_profile, print_syncs, times_ms
from kernels.runtime import retain_freed_memory
from tun3d.data.synthetic.generator import generate_scene
from tun3d.model import TUN3D, collate
from tun3d.model import tun3d as tun3d_module
from tun3d.model.postprocess import postprocess_detections, postprocess_walls


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _stages(model, scene, device):
    """Wall time (s) of each stage of one eval forward, the voxel counts, and the manager."""
    times, t = {}, time.perf_counter()

    def lap(name):
        nonlocal t
        _sync(device)
        now = time.perf_counter()
        times[name] = now - t
        t = now

    batch = collate([scene], model.config.voxel_size, model.config.color_mean, device=device)
    lap("voxelize")
    x = model._network_input(batch)  # the maps of the last forward (none in the first run)
    lap("maps")
    stages = model.backbone(x)
    lap("backbone")
    levels = model.neck(stages)
    lap("neck")
    det = [model.det_head(level) for level in levels]
    quantiles = model.layout_head.scene_quantiles(batch.points)
    wall_loc, _, wall_cls, wall_reg = model.layout_head(levels[1], quantiles)
    lap("heads")
    columns = model.config.class_columns(model.config.datasets[0].name)
    loc = torch.cat([lv.coords[:, 1:].float() * model.config.voxel_size for lv in levels])
    reg = torch.cat([r for r, _ in det])
    cls = torch.cat([c for _, c in det])[:, columns]
    postprocess_detections(loc, reg, cls, model.config.test)
    postprocess_walls(wall_loc, wall_reg, wall_cls, model.wall_param, model.config.test)
    lap("decoding")
    sizes = [len(batch.coords)] + [len(s) for s in stages] + [len(lv) for lv in levels]
    return times, sizes, stages[0].manager


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="scannet")
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="also profile N predicts with the torch profiler: the ops with the most "
                             "device (else CPU) time, and the launch and copy calls per predict")
    parser.add_argument("--host-profile", type=int, default=0, metavar="N",
                        help="also run N predicts under cProfile: the Python functions with the most "
                             "own and cumulative host time, and the layout each conv ran in")
    parser.add_argument("--ops", action="store_true",
                        help="count the torch ops one predict dispatches (views left out; on CUDA "
                             "nearly each is a kernel launch), its Warp launches and its host "
                             "read-backs, by name and by the repo line calling them")
    parser.add_argument("--syncs", action="store_true",
                        help="CUDA: list the lines of one predict that make the host wait for the "
                             "device (torch's sync debug mode), with their counts")
    parser.add_argument("--choices-of", choices=("cpu", "cuda"),
                        help="choose conv layouts, block sizes and map builders as on this device "
                             "type (e.g. `--choices-of cuda --ops` on a CPU box: the ops and host "
                             "read-backs of the CUDA predict's code path)")
    parser.add_argument("--convs", type=int, default=0, metavar="SCENES",
                        help="the GEMM arithmetic of every conv of one forward over SCENES rooms "
                             "(seeds from --seed; the convs found in one forward over the first, "
                             "only the maps built for the batch): its layout, fill, "
                             "multiply-adds of the pairs that exist and of what the layout computes, "
                             "the pair path's gathered plus scattered bytes and, in 16-bit, the "
                             "mma kernels' multiplies of the gather layout's 64-channel convs")
    parser.add_argument("--train-layouts", action="store_true",
                        help="with --convs: the layouts the tables choose for convs that need a "
                             "gradient (a training step's), not inference's")
    parser.add_argument("--time-layouts", action="store_true",
                        help="with --convs: also time each conv in every layout it can run in "
                             "(the forward, with --train-layouts forward + backward; --repeats "
                             "runs each, median), with the one-time build of the table the "
                             "layout reads, against the layout the tables choose")
    parser.add_argument("--amp", choices=tuple(AMP_DTYPES), default=None,
                        help="run every predict under torch.autocast in this dtype (the counts of "
                             "--ops and --host-profile too)")
    parser.add_argument("--retain-freed-memory", action="store_true",
                        help="have glibc keep the memory freed tensors leave for the next ones "
                             "(kernels.runtime.retain_freed_memory, as eval.run does on CPU): "
                             "no page faults after the first predicts")
    parser.add_argument("--no-plan", action="store_true",
                        help="build each kernel map when a conv first asks for it "
                             "(tun3d.model.tun3d.BUILD_MAPS_FIRST off; e.g. with --ops: where the "
                             "read-backs fall without the plan)")
    args = parser.parse_args(argv)
    if args.convs < 0:
        parser.error("--convs must be >= 0")
    if (args.train_layouts or args.time_layouts) and not args.convs:
        parser.error("--train-layouts and --time-layouts need --convs")
    device = torch.device(args.device)
    if args.retain_freed_memory and not retain_freed_memory():
        parser.error("--retain-freed-memory: this C library is not glibc")
    plan_before, tun3d_module.BUILD_MAPS_FIRST = tun3d_module.BUILD_MAPS_FIRST, not args.no_plan
    try:
        with _choices_as(args.choices_of, device.type), autocast(args.amp, device.type):
            _run(args, device)
    finally:
        tun3d_module.BUILD_MAPS_FIRST = plan_before


def _run(args, device):
    scene = generate_scene(args.seed, max_points=args.points, points_spacing=0.01)
    scene = {k: scene[k] for k in ("name", "points", "classes")}
    torch.manual_seed(0)
    model = TUN3D.from_config(args.config).to(device).eval()
    print(f"config {args.config}: {sum(p.numel() for p in model.parameters()):,} parameters; "
          f"scene {scene['name']}: {len(scene['points']):,} points; device {device}; "
          f"torch threads {torch.get_num_threads()}")

    rows, totals, faults = [], [], []
    with torch.no_grad():
        for i in range(args.repeats + 1):  # the first run compiles kernels and is dropped
            times, sizes, manager = _stages(model, scene, device)
            _sync(device)
            t, usage = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
            model.predict_batch([scene])
            _sync(device)
            if i:
                rows.append(times)
                totals.append(time.perf_counter() - t)
                faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - usage.ru_minflt)
    print("voxels: input {} | stages {} | head levels {}".format(
        sizes[0], " / ".join(map(str, sizes[1:5])), " / ".join(map(str, sizes[5:]))))
    # how full each kernel map's K x centres table is, and the rows of its active tile blocks
    # (the tile layout's functional.TILE_MIN_FILL compares the second)
    print("kernel maps, pairs / (K x centres) | pairs / tile rows:", ", ".join(
        f"{name[0]} stride {manager.stride(name[1])} K{m.volume}: "
        f"{m.n_pairs / (m.volume * m.n_centres):.2f} | {m.tile_fill:.2f}"
        for name, m in manager.kernel_maps().items() if m.n_centres and m.padded is not None))
    print(f"{'stage':<12}{'median ms':>12}")
    for name in rows[0]:
        print(f"{name:<12}{1e3 * statistics.median(r[name] for r in rows):>12.1f}")
    print(f"{'predict':<12}{1e3 * statistics.median(totals):>12.1f}")
    print(f"page faults per predict (median): {statistics.median(faults):,.0f}")
    if args.profile:
        with torch.no_grad():
            print_profile(lambda: model.predict_batch([scene]), device, args.profile, "predict")
    if args.host_profile:
        _host_profile(model, scene, device, args.host_profile)
    if args.ops:
        _op_counts(model, scene)
    if args.syncs and device.type == "cuda":
        def predict():
            with torch.no_grad():
                model.predict_batch([scene])
        print_syncs(predict, "predict")
    if args.convs:
        scenes = [scene] + [generate_scene(args.seed + i, max_points=args.points, points_spacing=0.01)
                            for i in range(1, args.convs)]
        _conv_arithmetic(model, scenes, device, args.train_layouts,
                         args.repeats if args.time_layouts else 0)


def _conv_arithmetic(model, scenes, device, for_training: bool, time_repeats: int = 0):
    """Per conv of one forward over ``scenes``, as the layout tables choose for it (for training:
    convs that need a gradient): n_out, K, C_in, C_out, fill (pairs / (K x n_out)), GFLOP of the
    pairs that exist and of what the layout multiplies (padded and gather layouts: every K x
    centre slot, misses as zero rows), and for the pair path the bytes it gathers and scatters
    (pairs x (C_in + C_out) x 4, fp32), and for 16-bit gather-layout convs of whole 64-channel
    blocks the forward's GFLOP on the mma kernels (:func:`~kernels.sparse.mma_conv.multiplied_rows`:
    the offsets a block of sorted rows has no partner at skipped; "-" otherwise). The convs are found in one predict; their maps are then
    built for the batch from its plan, without running a conv. ``time_repeats`` > 0: then
    :func:`_time_layouts` of each conv.
    """
    import collections
    from kernels.sparse import functional, mma_conv
    convs, record = [], functional._conv_forward

    def recording(feats, weight, kernel_map, *args):
        convs.append((kernel_map, weight.shape))
        return record(feats, weight, kernel_map, *args)

    functional._conv_forward = recording
    try:
        with torch.no_grad():
            x = model._network_input(collate(scenes[:1], model.config.voxel_size,
                                             model.config.color_mean, device=device))
            model.neck(model.backbone(x))
    finally:
        functional._conv_forward = record
    names = {}  # id of a cached map -> (cache name, index in a cached tuple or None)
    for name, value in x.manager._cache.items():
        for i, item in enumerate(value if isinstance(value, tuple) else (value,)):
            names[id(item)] = (name, i if isinstance(value, tuple) else None)
    batch = collate(scenes, model.config.voxel_size, model.config.color_mean, device=device)
    with torch.no_grad():
        manager = model._network_input(batch).manager
    dtype = functional.compute_dtype(torch.empty(0, device=device))
    totals = collections.defaultdict(lambda: [0, 0.0, 0.0, 0.0, 0.0])
    print(f"convs of one forward over {len(scenes)} scene(s), {len(batch.coords):,} voxels, "
          f"{'training' if for_training else 'inference'} layouts in {dtype}:")
    print(f"{'layout':<8}{'n_out':>9}{'K':>4}{'C_in':>6}{'C_out':>6}{'fill':>6}{'GFLOP':>9}"
          f"{'computed':>10}{'pair MB':>9}{'mma':>9}")
    batch_convs = []
    for kernel_map, (k, c_in, c_out) in convs:
        name, index = names[id(kernel_map)]
        m = manager._cache[name] if index is None else manager._cache[name][index]
        layout = functional._layout(m, c_in, c_out, dtype, for_training)
        fill = m.n_pairs / (k * m.n_out) if m.n_out else 0.0
        batch_convs.append((name[0], m, (k, c_in, c_out), fill, layout))
        useful = 2 * m.n_pairs * c_in * c_out
        slots = {"padded": m.n_out if m.centre_is_out else m.n_in, "gather": m.n_out}.get(layout)
        computed = useful if slots is None else 2 * m.volume * slots * c_in * c_out
        moved = m.n_pairs * (c_in + c_out) * 4 if layout == "pairs" else 0
        on_mma = layout == "gather" and mma_conv.supports_channels(c_in, c_out, dtype)
        mma = 2 * mma_conv.multiplied_rows(m.out_table, m.out_order, m.n_in) * c_in * c_out if on_mma else 0
        print(f"{layout:<8}{m.n_out:>9}{k:>4}{c_in:>6}{c_out:>6}{fill:>6.2f}{useful / 1e9:>9.2f}"
              f"{computed / 1e9:>10.2f}{moved / 1e6:>9.1f}" + (f"{mma / 1e9:>9.2f}" if on_mma else f"{'-':>9}"))
        for key in (layout, "all"):
            t = totals[key]
            t[0] += 1
            t[1] += useful / 1e9
            t[2] += computed / 1e9
            t[3] += moved / 1e9
            t[4] += mma / 1e9
    for key, (n, useful, computed, moved, mma) in totals.items():
        print(f"{key}: {n} convs, {useful:.1f} GFLOP of pairs, {computed:.1f} GFLOP computed"
              + (f", {moved:.2f} GB gathered + scattered" if moved else "")
              + (f", {mma:.1f} GFLOP on the mma kernels" if mma else ""))
    if time_repeats:
        _time_layouts(batch_convs, dtype, for_training, time_repeats, device)


def _time_layouts(convs, dtype, for_training: bool, repeats: int, device):
    """Per conv (``(map kind, kernel map, weight shape, fill, chosen layout)``), the median ms of its
    forward (``for_training``: forward + backward of feats and weight) on random feats in
    ``dtype`` in each layout it can run in, plus (after "+") the one-time build of the table that
    layout reads (the pair lists, a transposed map's output table, the mma kernels' row orders),
    timed on a fresh copy of the map; then the sums over all convs: the chosen layouts', and each
    conv's fastest's. Where the gather layout runs on the mma kernels (CUDA, 16-bit), it is also
    timed as row gathers + ``mm`` ("gather, mm")."""
    from kernels.sparse import functional
    from kernels.sparse.kmap import KernelMap

    def fresh(m):
        copy = KernelMap(m.padded, m.centre_is_out, m.identity, m.n_in, m.n_out, m.device)
        copy._counts = m.counts
        return copy

    def mma_tables(m):  # what the mma kernels read: the output side's table and row order, and
        # for a map that is not its own mirror the input side's (its input gradient)
        return (m.out_table, m.out_order) + (() if m.mirrored else (m.in_table, m.in_order))

    mma = functional.MMA_GATHER.get(device.type, False) and dtype.itemsize == 2
    builds = {"pairs": lambda m: m.pairs, "padded": lambda m: None,
              "gather": mma_tables if mma else (lambda m: m.out_table), "gather, mm": lambda m: m.out_table}
    generator = torch.Generator(device).manual_seed(0)
    layouts = ("pairs", "padded", "gather") + (("gather, mm",) if mma else ())
    print(f"\nms per conv, {'forward + backward' if for_training else 'forward'} in {dtype} "
          f"(median of {repeats}) + the build of the table it reads; * the tables' choice:")
    print(f"{'kind':<11}{'n_in':>9}{'n_out':>9}{'K':>4}{'C':>8}{'fill':>6}"
          + "".join(f"{name:>16}" for name in layouts))
    chosen_total, best_total = 0.0, 0.0
    for kind, m, (k, c_in, c_out), fill, chosen in convs:
        feats = torch.randn(m.n_in, c_in, device=device, dtype=dtype, generator=generator)
        weight = torch.randn(k, c_in, c_out, device=device, generator=generator) / (k * c_in) ** 0.5
        grad = torch.randn(m.n_out, c_out, device=device, dtype=dtype, generator=generator)
        feats.requires_grad_(for_training)
        weight.requires_grad_(for_training)
        cells, times = [], {}
        for layout in layouts:
            if m.padded is None and layout != "pairs":  # the identity map: one plain GEMM
                cells.append(f"{'-':>16}")
                continue
            build = statistics.median(times_ms(lambda: builds[layout](fresh(m)), device, repeats))
            target = fresh(m)
            builds[layout](target)

            runs_as = "gather" if layout == "gather, mm" else layout

            def run():
                if not for_training:
                    with torch.no_grad():
                        functional._conv_forward(feats, weight, target, runs_as)
                    return
                out = functional._SparseConvFunction.apply(feats, weight, target, runs_as)
                out.backward(grad)
                feats.grad = weight.grad = None
            was_on = functional.MMA_GATHER.get(device.type, False)
            functional.MMA_GATHER[device.type] = was_on and layout == runs_as
            try:
                times[layout] = statistics.median(times_ms(run, device, repeats)), build
            finally:
                functional.MMA_GATHER[device.type] = was_on
            cell = f"{times[layout][0]:.2f}+{build:.2f}" + ("*" if layout == chosen else " ")
            cells.append(f"{cell:>16}")
        chosen_total += sum(times[chosen])
        best_total += min(sum(t) for t in times.values())
        print(f"{kind:<11}{m.n_in:>9}{m.n_out:>9}{k:>4}{f'{c_in}>{c_out}':>8}{fill:>6.2f}"
              + "".join(cells))
    print(f"all {len(convs)} convs: {chosen_total:.2f} ms in the chosen layouts, {best_total:.2f} ms "
          f"in each conv's fastest (builds included)")


@contextlib.contextmanager
def _choices_as(source: str | None, target: str):
    """Within the context, device type ``target`` makes the per-device algorithm choices of
    device type ``source`` (None: its own)."""
    from kernels import nms
    from kernels.sparse import functional, kmap
    tables = (functional.PADDED_MAX_ELEMENTS, functional.PADDED_MIN_INPUT_FILL,
              functional.GATHER_MIN_FILL, functional.TILE_MIN_FILL,
              functional._BLOCK_ELEMENTS, functional._GATHER_BLOCK_ELEMENTS, kmap.HALF_LOOKUP,
              kmap.STRIDED_FROM_INPUTS, nms.TRIM_MASK_ROWS, functional.WARP_GATHER_LAYOUTS)
    saved = [table.get(target) for table in tables]
    try:
        if source is not None:
            for table in tables:
                table[target] = table[source]
        yield
    finally:
        for table, value in zip(tables, saved):
            table[target] = value


def _host_profile(model, scene, device, n):
    """cProfile ``n`` predicts (after the timed ones, :func:`bench.timing.print_host_profile`),
    with how many convs ran in each layout per predict."""
    import collections
    from kernels.sparse import functional
    layouts = collections.Counter()
    choose = functional._layout

    def counted(*args, **kwargs):
        layout = choose(*args, **kwargs)
        layouts[layout] += 1
        return layout

    def predict():
        with torch.no_grad():
            model.predict_batch([scene])

    functional._layout = counted
    try:
        print_host_profile(predict, device, n, "predict")
    finally:
        functional._layout = choose
    print("convs per predict by layout: " + ", ".join(f"{k} {v / n:g}" for k, v in layouts.most_common()))


# ops that only make a view of their input (no kernel on any device)
_VIEW_OPS = {"view", "_unsafe_view", "slice", "select", "t", "transpose", "permute", "unsqueeze",
             "squeeze", "reshape", "expand", "as_strided", "alias", "detach", "lift_fresh", "unbind",
             "split_with_sizes", "narrow"}


# ops whose output size depends on the data: on CUDA the host waits for the device to learn it
_SIZE_READING_OPS = {"nonzero", "_unique2", "unique_dim", "unique_consecutive", "masked_select",
                     "repeat_interleave"}
# tensor methods that bring values to the host (a wait for the device on CUDA)
_READ_BACK_METHODS = ("item", "tolist", "cpu", "numpy", "__bool__", "__int__", "__float__",
                      "__index__")


def _op_counts(model, scene, top=25):
    """One predict's non-view torch ops (on CUDA nearly each is a kernel launch), Warp launches
    and host read-backs (value reads such as ``.tolist()``, ops whose output size depends on the
    data, boolean-mask indexing; ``.cpu().tolist()`` counts twice), each by name and by the
    innermost line of this repo calling it (for Warp launches, the line calling ``launch``)."""
    import collections
    import os
    import traceback
    import warp as wp
    from torch.utils._python_dispatch import TorchDispatchMode
    from warp._src.context import Launch
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__))) + os.sep
    counts = {kind: (collections.Counter(), collections.Counter())
              for kind in ("torch ops", "Warp launches", "host read-backs")}
    phase = ["voxelize"]  # the predict's phase, switched by the wrappers of its two stages below
    by_phase = {kind: collections.Counter() for kind in counts}

    def count(kind, name):
        by_name, by_line = counts[kind]
        by_name[name] += 1
        by_phase[kind][phase[0]] += 1
        skip = ("model_forward.py", "runtime.py") if kind == "Warp launches" else ("model_forward.py",)
        caller = next((f for f in reversed(traceback.extract_stack()[:-2])
                       if f.filename.startswith(root) and not f.filename.endswith(skip)), None)
        by_line["?" if caller is None else f"{caller.filename[len(root):]}:{caller.lineno}"] += 1

    class Count(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            name = func.overloadpacket.__name__
            if name not in _VIEW_OPS:
                count("torch ops", name)
            bool_index = name in ("index", "index_put_") and any(
                isinstance(t, torch.Tensor) and t.dtype == torch.bool for t in args[1] if t is not None)
            if name in _SIZE_READING_OPS or bool_index:
                count("host read-backs", name + ("[bool mask]" if bool_index else ""))
            return func(*args, **(kwargs or {}))

    def counted(owner, attr, kind, name):
        original = getattr(owner, attr)

        def wrapper(*args, **kwargs):
            if kind != "Warp launches" or not kwargs.get("record_cmd"):  # a recorded one launches later
                count(kind, name)
            return original(*args, **kwargs)
        return original, wrapper

    patches = [(torch.Tensor, m, "host read-backs", m) for m in _READ_BACK_METHODS] + [
        (Launch, "launch", "Warp launches", "replayed"), (wp, "launch", "Warp launches", "wp.launch"),
        (wp, "launch_tiled", "Warp launches", "wp.launch_tiled")]
    def entering(stage, then):
        method = getattr(model, stage)

        def wrapper(*args):
            phase[0] = then[0]
            out = method(*args)
            phase[0] = then[1]
            return out
        return wrapper

    originals = []
    try:
        for owner, attr, kind, name in patches:
            original, wrapper = counted(owner, attr, kind, name)
            originals.append((owner, attr, original))
            setattr(owner, attr, wrapper)
        # instance attributes shadowing the methods, deleted below
        model._network_input = entering("_network_input", ("maps", "forward"))
        model._run = entering("_run", ("maps", "decoding"))
        with torch.no_grad(), Count():
            model.predict_batch([scene])
    finally:
        for owner, attr, original in originals:
            setattr(owner, attr, original)
        for stage in ("_network_input", "_run"):
            model.__dict__.pop(stage, None)
    phases = ("voxelize", "maps", "forward", "decoding")
    print("by phase (voxelize: collate; maps: every coordinate set and kernel map, built from the "
          "last forward's plan; forward: network and heads; decoding: NMS):")
    print(f"{'':18}" + "".join(f"{p:>10}" for p in phases))
    for kind, per in by_phase.items():
        print(f"{kind:18}" + "".join(f"{per[p]:10d}" for p in phases))
    for kind, (by_name, by_line) in counts.items():
        print(f"{kind} in one predict{' (views left out)' if kind == 'torch ops' else ''}: "
              f"{sum(by_name.values())}; by name: "
              + ", ".join(f"{k} {v}" for k, v in by_name.most_common(top)))
        for line, n in by_line.most_common(top):
            print(f"{n:5d}  {line}")


if __name__ == "__main__":
    main()
