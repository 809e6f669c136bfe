"""TUN3D speed: ``model.predict`` end to end, backbone+neck forward and a training step, against the
same architecture in spconv 2.x (``bench/spconv_peer.py``) measured in the same process.

    python -m bench.model_speed [--device cuda] [--points 100000] [--batch 16] [--repeats 30]

The scene is a generated synthetic room of ``--points`` points (ScanNet-size by default), voxelized
at 1 cm; the model has random weights (seed 0: the same boxes decoded in every run). The spconv
peer is skipped (with a note) where spconv is not installed. Reports median and p90 milliseconds,
the ratio peer / ours, and peak memory of the training steps.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import functools

import torch

from bench.timing import (AMP_DTYPES, autocast, median_p90, print_host_profile, print_profile,
                          print_syncs, times_ms)
from kernels.sparse import functional as sparse_functional
from kernels.sparse import kmap
from kernels.sparse import mma_conv
from kernels.sparse import modules as sparse_modules
from kernels.sparse.tensor import _BUILDERS, CoordinateManager
from training.run import prepared_batches
from tun3d.data.synthetic import generate_scene
from tun3d.model import TUN3D
from tun3d.model import tun3d as tun3d_module
from tun3d.model.batch import collate


def _fill_or_none(text: str):
    """--gather-min-fill's, --padded-min-input-fill's and --mma-min-fill's values: a fill
    fraction, or "none"."""
    if text.lower() == "none":
        return "none"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a fraction or 'none', got {text!r}") from None


def _ranged(name: str, fn):
    """``fn`` run inside a profiler range ``name``."""
    @functools.wraps(fn)
    def run(*args, **kwargs):
        with torch.profiler.record_function(name):
            return fn(*args, **kwargs)
    return run


@contextlib.contextmanager
def _named_ranges():
    """Within it our work runs in profiler ranges (a few microseconds of host time each: only for
    the profiled runs), which ``--profile`` times on the host and the device:
    ``conv <layout> forward|backward <N_in>><N_out> K<volume> <C_in>><C_out>`` for each conv
    layout's forward and backward (``sparse_functional._LAYOUT_FUNCTIONS``), ``maps <builder>``
    for each of the coordinate manager's builders (kernel maps, downsamplings, unions, hash
    tables) and ``maps row order``, ``maps inverted table``, ``maps read counts`` for what the
    convs derive from the maps on first use; a predict's ``collate``, ``network`` (maps, backbone,
    neck, heads) and ``decode detections`` / ``decode walls``. Everything is unwrapped on
    leaving."""
    def ranged_layout(layout, what, fn):
        def run(feats, *args):  # forward (feats, w, map, ...), backward (feats, grad_out, w, map, ...)
            w, kernel_map = (args[0], args[1]) if what == "forward" else (args[1], args[2])
            name = (f"conv {layout} {what} {kernel_map.n_in}>{kernel_map.n_out} K{w.shape[0]} "
                    f"{w.shape[1]}>{w.shape[2]}")
            with torch.profiler.record_function(name):
                return fn(feats, *args)
        return run
    layouts = dict(sparse_functional._LAYOUT_FUNCTIONS)
    for layout, (forward, backward) in layouts.items():
        sparse_functional._LAYOUT_FUNCTIONS[layout] = (ranged_layout(layout, "forward", forward),
                                                       ranged_layout(layout, "backward", backward))
    wrapped = [(CoordinateManager, builder, f"maps {builder}") for builder, _ in _BUILDERS.values()]
    wrapped += [(CoordinateManager, "table", "maps table"), (kmap, "_sorted_by_offsets", "maps row order"),
                (kmap.KernelMap, "_partners_table", "maps inverted table"),
                (kmap, "read_counts", "maps read counts"), (tun3d_module, "collate", "collate"),
                (tun3d_module.TUN3D, "_run", "network"),
                (tun3d_module, "postprocess_detections", "decode detections"),
                (tun3d_module, "postprocess_walls", "decode walls")]
    saved = [(owner, attr, getattr(owner, attr)) for owner, attr, _ in wrapped]
    for owner, attr, name in wrapped:
        setattr(owner, attr, _ranged(name, getattr(owner, attr)))
    try:
        yield
    finally:
        sparse_functional._LAYOUT_FUNCTIONS.update(layouts)
        for owner, attr, fn in saved:
            setattr(owner, attr, fn)


def _layouts(text: str) -> tuple:
    """--warp-gather's value: comma-separated layout names, or "none"."""
    names = () if text.lower() == "none" else tuple(text.split(","))
    unknown = set(names) - {"padded", "gather"}
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown layouts {sorted(unknown)} (padded, gather, or none)")
    return names


def timed(fn, device, repeats, warmup=3):
    return median_p90(times_ms(fn, device, repeats, warmup))


def prepared_ahead_ms(prepare, step, scenes, device, repeats, steps=8):
    """Median and p90 ms per step over passes of ``steps`` batches of ``scenes``, each batch
    prepared (``prepare(scenes)``) on a background thread during the step before
    (``training.run.prepared_batches``, as the training loop does) and passed to ``step``."""
    def one_pass():
        for _, prepared in prepared_batches([scenes] * steps, prepare, device):
            step(prepared)
    return median_p90([t / steps for t in times_ms(one_pass, device, repeats, warmup=1)])


def peak_memory(fn, device):
    if device.type != "cuda":
        return float("nan")
    torch.cuda.synchronize(device)
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    torch.cuda.synchronize(device)
    return torch.cuda.max_memory_allocated(device) / 2**20


def surrogate_loss(outputs) -> torch.Tensor:
    """Both sides' training loss: the mean squares of every head output (the network and its
    backward alone). ``outputs``: per level a pair of head outputs."""
    return sum((a.float() ** 2).mean() + (b.float() ** 2).mean() for a, b in outputs)


def head_outputs(model, x) -> list:
    """Per level the detection head's pair of outputs on the network input ``x`` (our side of the
    surrogate step: backbone, neck and heads, without the layout head and the decoding)."""
    return [model.det_head(level) for level in model.neck(model.backbone(x))]


def optimizer_step(loss_fn, optimizer, amp) -> None:
    """One training step: ``loss_fn()`` under ``amp``, its backward and the optimizer's step."""
    with amp:
        loss = loss_fn()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


def _phase_rows(batch, network_input, ours_step, peer_step, n, device, repeats) -> list:
    """Table rows (name, median, p90, peer's (median, p90) or None) of the training step's phases
    timed apart: the collate (``batch()``), ours with the kernel maps (``network_input(batch)``:
    ``TUN3D._network_input``), and each side's step on a batch collated beforehand: ours with its
    kernel maps built in the step (``ours_step(network_input(collated))``, as spconv builds its
    indices in its forward: the two steps do the same work) and on one input tensor whose manager
    already holds every map, and every table and row order of them, that the step uses (built in
    the warm-up step); ``peer_step(collated)``, or None. ``n``: scenes per batch."""
    collated = batch()
    x = network_input(collated)
    peer_t = None
    if peer_step is not None:
        peer_t = timed(lambda: peer_step(collated), device, repeats, warmup=2)
    return [(f"phase: collate (voxelize), batch {n}", *timed(batch, device, repeats), None),
            (f"phase: collate + our kernel maps, batch {n}",
             *timed(lambda: network_input(batch()), device, repeats), None),
            (f"phase: step on a collated batch (ours: maps built in it), batch {n}",
             *timed(lambda: ours_step(network_input(collated)), device, repeats, warmup=2), peer_t),
            (f"phase: step on a collated batch (ours: maps built before), batch {n}",
             *timed(lambda: ours_step(x), device, repeats, warmup=2), peer_t)]


def _set_training_fills(table: dict, device_type: str, fill) -> None:
    """Set the training entries of ``table[device_type]`` (a tuple of fill thresholds whose last
    entry is inference's, e.g. ``functional.GATHER_MIN_FILL``) to ``fill`` ('none': None), keeping
    inference's (None where the table has no entry for the device type)."""
    entry = table.get(device_type, (None,) * len(table["cpu"]))
    table[device_type] = (None if fill == "none" else fill,) * (len(entry) - 1) + (entry[-1],)

def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--config", default="synthetic")
    p.add_argument("--points", type=int, default=100_000)
    p.add_argument("--batch", type=int, default=16, help="scenes per training step")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--no-train", action="store_true", help="skip the training-step rows")
    p.add_argument("--amp", choices=tuple(AMP_DTYPES), default=None,
                   help="autocast dtype for ours and the peer (spconv 2.3 has no bf16 kernels: use fp16 with it)")
    p.add_argument("--padded-max-elements", type=int, default=None,
                   help="override kernels.sparse.functional.PADDED_MAX_ELEMENTS for the device, "
                        "training and inference convs alike (largest K x centres x channels run "
                        "on the padded layout; to tune it)")
    p.add_argument("--padded-min-input-fill", type=_fill_or_none, default=None, metavar="F",
                   help="run our convs centred on their inputs (transposed convs) whose pairs fill "
                        "at least F of the inputs' K x N table on the padded layout whatever its "
                        "size, 'none': by the size limit alone (functional.PADDED_MIN_INPUT_FILL's "
                        "training entry on the device)")
    p.add_argument("--gather-block-elements", type=int, default=None, metavar="N",
                   help="rows x K x C_in of one gathered block of our gather layout "
                        "(functional._GATHER_BLOCK_ELEMENTS on the device; fewer, larger blocks: "
                        "fewer launches, a larger buffer)")
    p.add_argument("--warp-gather", type=_layouts, default=None, metavar="LAYOUTS",
                   help="the layouts whose row gathers run the Warp kernel instead of index_select "
                        "on a copy of the source with its fill row, comma-separated ('padded,gather'), "
                        "or 'none' (functional.WARP_GATHER_LAYOUTS on the device)")
    p.add_argument("--tile-min-fill", type=float, default=None, metavar="F",
                   help="run our convs whose kernel maps fill at least F of their K x centres table "
                        "on the tile layout (kernels.sparse.tile_conv, functional.TILE_MIN_FILL; "
                        "experimental; 0: every conv it takes)")
    p.add_argument("--mma", choices=("on", "off"), default=None,
                   help="run our gather layout's 16-bit GEMMs on the tensor-core kernels of "
                        "kernels.sparse.mma_conv (on) or as a row gather and torch.mm (off) "
                        "(functional.MMA_GATHER on the device)")
    p.add_argument("--mma-rows", choices=("sorted", "voxel"), default=None,
                   help="the order in which those kernels take a map's outputs: grouped by their "
                        "offsets with a partner (sorted: blocks skip offsets) or voxel order "
                        "(functional.MMA_SORTED_ROWS)")
    p.add_argument("--mma-input-grad", choices=("on", "off"), default=None,
                   help="the input gradient of our strided and transposed convs on the gather layout "
                        "on those kernels through the inputs' table (on) or on the pair path (off) "
                        "(functional.MMA_INPUT_SIDE)")
    p.add_argument("--mma-min-fill", nargs=2, type=_fill_or_none, default=None, metavar=("TRAIN", "INFER"),
                   help="our 16-bit convs whose channels those kernels take run on them (the gather "
                        "layout) from this fill on, ahead of the other rules, for convs that need a "
                        "gradient and inference convs (onto their outputs only); 'none': by the "
                        "other rules (functional.MMA_MIN_FILL on the device)")
    p.add_argument("--mma-min-blocks-per-sm", type=int, default=None, metavar="N",
                   help="grids of those kernels with fewer blocks per SM take smaller blocks "
                        "(gather_gemm 64 output channels, weight_grad fewer rows a chunk); 0: the "
                        "widest blocks always (kernels.sparse.mma_conv.MIN_BLOCKS_PER_SM)")
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="after the timings, profile N predicts, forwards and training steps (surrogate loss; "
                        "ours also with the TUN3D losses) "
                        "of ours and of the peer with the torch profiler: top ops, device vs wall "
                        "time, the host time and (CUDA) the device time of the kernels launched "
                        "in each conv (ours by layout, map size and channels, the peer's by rows "
                        "and channels), in each of our kernel-map builders and derivations, in "
                        "the collate and in a predict's network and decoding, each with its torch "
                        "ops and (CUDA) kernel launches; launches and copies per call")
    p.add_argument("--host-profile", type=int, default=0, metavar="N",
                   help="after the timings, cProfile N calls of each of ours: predict, forward, the "
                        "training step, the step on a batch whose kernel maps are built (no host "
                        "wait in it: its host cost of queueing the work) and the building of those "
                        "maps from a collated batch; per call, the "
                        "functions with the most own and cumulative host time")
    p.add_argument("--gather-min-fill", type=_fill_or_none, default=None, metavar="F",
                   help="run our training convs whose kernel maps fill at least F of their output "
                        "table on the gather layout, 'none': on none of them, fp32 and fp16 / bf16 "
                        "alike (functional.GATHER_MIN_FILL's training entries)")
    switches = {  # on/off flags, each turning one of our choices (or both sides' TF32) around
        "--no-fold": "run our inference BatchNorms apart from their convs "
                     "(kernels.sparse.modules.FOLD_BATCHNORM = False)",
        "--no-plan": "build each of our kernel maps when a conv first asks for it, not all of the "
                     "last forward's before the first conv (tun3d.model.tun3d.BUILD_MAPS_FIRST)",
        "--tf32": "fp32 GEMMs on TF32 tensor cores, ours (torch.backends.cuda.matmul.allow_tf32) "
                  "and the peer's (spconv.constants.SPCONV_ALLOW_TF32) alike",
        "--phases": "also time the training step's phases apart: the batch's collate (voxelization, "
                    "both sides'), ours with its kernel maps built, and each side's step on a "
                    "collated batch (spconv building its indices in its forward; ours building "
                    "its kernel maps in the step, the same work, and with every map and map "
                    "table the step uses built already)",
        "--syncs": "CUDA: after the timings, list the lines of one predict, forward and training "
                   "step of ours (surrogate loss, and TUN3D losses) that make the host wait for "
                   "the device (torch's sync debug mode), with their counts",
    }
    for flag, text in switches.items():
        p.add_argument(flag, action="store_true", help=text)
    args = p.parse_args(argv)
    if args.host_profile < 0:
        p.error(f"--host-profile must be 0 (off) or a number of calls, got {args.host_profile}")
    device = torch.device(args.device)
    torch.backends.cuda.matmul.allow_tf32 = args.tf32
    sparse_modules.FOLD_BATCHNORM = not args.no_fold
    tun3d_module.BUILD_MAPS_FIRST = not args.no_plan
    if args.warp_gather is not None:
        sparse_functional.WARP_GATHER_LAYOUTS[device.type] = args.warp_gather
    if args.padded_max_elements is not None:
        sparse_functional.PADDED_MAX_ELEMENTS[device.type] = (args.padded_max_elements,) * 2
    if args.gather_min_fill is not None:
        _set_training_fills(sparse_functional.GATHER_MIN_FILL, device.type, args.gather_min_fill)
    if args.padded_min_input_fill is not None:
        _set_training_fills(sparse_functional.PADDED_MIN_INPUT_FILL, device.type,
                            args.padded_min_input_fill)
    if args.gather_block_elements is not None:
        sparse_functional._GATHER_BLOCK_ELEMENTS[device.type] = args.gather_block_elements
    if args.tile_min_fill is not None:
        sparse_functional.TILE_MIN_FILL[device.type] = args.tile_min_fill
    if args.mma is not None:
        sparse_functional.MMA_GATHER[device.type] = args.mma == "on"
    if args.mma_rows is not None:
        sparse_functional.MMA_SORTED_ROWS = args.mma_rows == "sorted"
    if args.mma_input_grad is not None:
        sparse_functional.MMA_INPUT_SIDE = args.mma_input_grad == "on"
    if args.mma_min_blocks_per_sm is not None:
        if args.mma_min_blocks_per_sm < 0:
            p.error(f"--mma-min-blocks-per-sm must be 0 or more, got {args.mma_min_blocks_per_sm}")
        mma_conv.MIN_BLOCKS_PER_SM = args.mma_min_blocks_per_sm
    if args.mma_min_fill is not None:
        sparse_functional.MMA_MIN_FILL[device.type] = tuple(None if f == "none" else f for f in args.mma_min_fill)
    limits = sparse_functional.PADDED_MAX_ELEMENTS.get(device.type, (0, 0))
    print(f"padded layout up to {limits[0]} elements (training convs), {limits[1]} (inference); "
          f"gather layout from fill {sparse_functional.GATHER_MIN_FILL.get(device.type)} "
          f"(training fp32, training 16-bit, inference), padded for transposed convs from "
          f"input-side fill {sparse_functional.PADDED_MIN_INPUT_FILL.get(device.type)} (training, "
          f"inference); gather blocks of "
          f"{sparse_functional._GATHER_BLOCK_ELEMENTS.get(device.type)} elements; tile layout from "
          f"fill {sparse_functional.TILE_MIN_FILL.get(device.type)}; BatchNorm folded in inference: "
          f"{sparse_modules.FOLD_BATCHNORM}; Warp row gathers in layouts "
          f"{sparse_functional.WARP_GATHER_LAYOUTS.get(device.type, ())}; gather layout on the mma "
          f"kernels: {sparse_functional.MMA_GATHER.get(device.type, False)} (rows sorted: "
          f"{sparse_functional.MMA_SORTED_ROWS}, input-side gradients: "
          f"{sparse_functional.MMA_INPUT_SIDE}, from fill (training, inference): "
          f"{sparse_functional.MMA_MIN_FILL.get(device.type)}, smaller blocks below "
          f"{mma_conv.MIN_BLOCKS_PER_SM} a SM); maps built first: "
          f"{tun3d_module.BUILD_MAPS_FIRST}; TF32 GEMMs: {args.tf32}")
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({torch.get_num_threads()} threads)"
    n_distinct = 1 if args.no_train else min(args.batch, 4)  # the predict and forward use one
    scenes = [generate_scene(seed, max_points=args.points) for seed in range(n_distinct)]
    scenes = [scenes[i % len(scenes)] for i in range(args.batch)]
    # random weights, the same in every run (and as bench.model_forward's): a predict's decoding
    # then sees the same scores, and as many boxes, each time
    torch.manual_seed(0)
    model = TUN3D.from_config(args.config).to(device).eval()
    rows = []
    amp = autocast(args.amp if device.type == "cuda" else None, "cuda")

    one = collate(scenes[:1], model.config.voxel_size, device=device)

    def predict():
        with torch.no_grad(), amp:
            return model.predict(scenes[0]["points"])
    decoded = predict()
    print(f"scene: {len(scenes[0]['points'])} points -> {len(one.coords)} voxels; card: {card}; "
          f"a predict keeps {len(decoded['boxes'])} boxes and {len(decoded['walls'])} walls "
          "(random weights, seed 0)")
    rows.append(("predict (voxelize+net+NMS), 1 scene", *timed(predict, device, args.repeats), None))

    def ours_forward(batch):  # as in TUN3D._run: the maps of the last forward built first
        return head_outputs(model, model._network_input(batch))

    def fwd():
        with torch.no_grad(), amp:
            ours_forward(one)
    ours_fwd = timed(fwd, device, args.repeats)

    peer = None
    if args.amp == "bf16":
        print("note: spconv peer skipped (spconv 2.3 has no bf16 kernels; --amp fp16 runs both)")
    else:
        try:
            from bench.spconv_peer import SpconvTR3D, to_spconv
            from spconv import constants as spconv_constants
            spconv_constants.SPCONV_ALLOW_TF32 = args.tf32  # read by spconv's ops at each call
            peer = SpconvTR3D(n_classes=len(model.config.classes)).to(device).eval()
        except ImportError as err:
            print(f"note: spconv peer skipped ({err})")
    peer_fwd = None
    if peer is not None:
        # spconv's implicit GEMM finds no kernel for fp16 inputs with the fp32 weights autocast leaves
        # it in inference (spconv issue #563), so the fp16 peer forward runs a half copy of the peer
        half = args.amp == "fp16" and device.type == "cuda"
        peer_eval = copy.deepcopy(peer).half() if half else peer
        feats = one.feats.half() if half else one.feats

        def peer_forward():
            with torch.no_grad(), amp:
                peer_eval(to_spconv(one.coords, feats, 1))
        peer_fwd = timed(peer_forward, device, args.repeats)
    rows.append(("backbone+neck+heads forward, 1 scene", *ours_fwd, peer_fwd))
    # (what, function, training mode it was timed in) for --profile; --host-profile's training steps
    profiled = [("predict (ours)", predict, False), ("forward (ours)", fwd, False)] + (
        [("forward (spconv)", peer_forward, False)] if peer is not None else [])
    host_profiled = []

    if not args.no_train:
        model.train()
        optim = torch.optim.AdamW(model.parameters(), lr=1e-4)
        def collate_batch(batch_scenes=scenes):
            with torch.profiler.record_function("collate"):  # a range for --profile
                return collate(batch_scenes, model.config.voxel_size, device=device)
        batch = collate_batch()

        def ours_step(real_loss, x=None):  # x: a network input built beforehand (--phases)
            if real_loss:
                optimizer_step(lambda: model(batch)["loss"], optim, amp)
            else:  # the same surrogate as the peer: the network and its backward alone
                optimizer_step(lambda: surrogate_loss(ours_forward(collate_batch()) if x is None
                                                       else head_outputs(model, x)), optim, amp)
        mem = peak_memory(lambda: ours_step(False), device)
        surrogate = timed(lambda: ours_step(False), device, max(3, args.repeats // 3), warmup=2)
        peer_step_t, peer_mem = None, float("nan")
        if peer is not None:
            peer.train()
            peer_optim = torch.optim.AdamW(peer.parameters(), lr=1e-4)

            def peer_step(b=None):  # b: a batch collated beforehand (--phases)
                def loss():
                    collated = collate_batch() if b is None else b
                    return surrogate_loss(peer(to_spconv(collated.coords, collated.feats, len(scenes))))
                optimizer_step(loss, peer_optim, amp)
            peer_mem = peak_memory(peer_step, device)
            peer_step_t = timed(peer_step, device, max(3, args.repeats // 3), warmup=2)
        rows.append((f"train step (net fwd+bwd+AdamW), batch {args.batch}", *surrogate, peer_step_t))
        ahead_repeats = max(2, args.repeats // 10)
        rows.append((f"train step, next batch prepared during it (ours: collate + kernel maps, "
                     f"spconv: collate), batch {args.batch}",
                     *prepared_ahead_ms(lambda s: model.prepare(collate_batch(s)),
                                        lambda b: ours_step(False, b.network_input), scenes, device,
                                        ahead_repeats),
                     None if peer is None else prepared_ahead_ms(collate_batch, peer_step, scenes,
                                                                 device, ahead_repeats)))
        profiled += [("train step (ours)", lambda: ours_step(False), True),
                     ("train step with TUN3D losses (ours)", lambda: ours_step(True), True)]
        if peer is not None:
            profiled.append(("train step (spconv)", peer_step, True))
        if args.host_profile:
            built = model._network_input(batch)
            host_profiled = [("train step (ours)", lambda: ours_step(False), True),
                             ("train step on built maps (ours)", lambda: ours_step(False, built), True),
                             ("kernel maps of a collated batch (ours)",
                              lambda: model._network_input(batch), True)]
        if args.phases:
            rows += _phase_rows(collate_batch, model._network_input, lambda x: ours_step(False, x),
                                peer_step if peer is not None else None, args.batch, device,
                                max(3, args.repeats // 3))
        rows.append((f"train step with TUN3D losses + assignment, batch {args.batch}",
                     *timed(lambda: ours_step(True), device, max(3, args.repeats // 3), warmup=2), None))
        print(f"peak memory of the train step: ours {mem:.0f} MiB, spconv {peer_mem:.0f} MiB")

    print(f"\n| {card} | ours median (ms) | ours p90 (ms) | spconv median (ms) | spconv / ours |\n|---|---|---|---|---|")
    for name, med, p90, peer_t in rows:
        peer_s = f"{peer_t[0]:.2f}" if peer_t else "-"
        ratio = f"{peer_t[0] / med:.2f}x" if peer_t else "-"
        print(f"| {name} | {med:.2f} | {p90:.2f} | {peer_s} | {ratio} |")
    def in_their_modes(entries):
        """(what, fn) of each (what, fn, training), the models first set to the mode it was timed
        in (the training rows leave them in training mode)."""
        for what, fn, training in entries:
            model.train(training)
            if peer is not None:
                peer.train(training)
            yield what, fn

    if args.syncs and device.type == "cuda":
        for what, fn in in_their_modes([("predict", predict, False)]
                                       + [e for e in profiled if e[0].endswith("(ours)")]):
            print_syncs(fn, what)
    if args.host_profile:
        for what, fn in in_their_modes([("predict", predict, False), ("forward (ours)", fwd, False)]
                                       + host_profiled):
            print_host_profile(fn, device, args.host_profile, what)
    if args.profile:
        peer_ranges = contextlib.nullcontext()
        if peer is not None:
            from bench.spconv_peer import named_conv_ranges
            peer_ranges = named_conv_ranges()
        with peer_ranges, _named_ranges():
            for what, fn in in_their_modes(profiled):
                print_profile(fn, device, args.profile, what,
                              ranges=("conv ", "maps ", "collate", "network", "decode "))


if __name__ == "__main__":
    main()
