"""Our training step under two or more settings of one library switch, alternating in one process
(a change measured side by side on one machine, whose host and clocks drift between runs and
differ from the next machine's).

    python -m bench.step_ab --switch kernels.sparse.mma_conv.MIN_BLOCKS_PER_SM=0,2
    python -m bench.step_ab --switch "kernels.sparse.functional.MMA_GATHER[cuda]=True,False" --rounds 3

``--switch NAME=V1,V2,...``: NAME is a module attribute (``package.module.ATTRIBUTE``), or one
entry of a dict attribute (``...ATTRIBUTE[key]``); each value is a Python literal (numbers,
True / False / None, strings, tuples). The step is the network's forward, the surrogate loss
(mean squares of the head outputs, as ``bench.model_speed``), backward and AdamW on ``--batch``
generated scenes (four distinct ones, repeated), under ``--amp`` on CUDA. Per round and setting
(the settings alternating within each round): the step on a batch collated beforehand with its
kernel maps built in it, the same with every map built before (``TUN3D._network_input`` once), the full
step (collate included), medians and p90 of ``--repeats``, and on CUDA the step's device time
(torch profiler, maps built before). The switch is restored at the end.
"""
from __future__ import annotations

import argparse
import ast
import importlib

import torch

from bench.model_speed import surrogate_loss, head_outputs, optimizer_step
from bench.timing import AMP_DTYPES, autocast, device_ms, median_p90, times_ms
from tun3d.data.synthetic import generate_scene
from tun3d.model import TUN3D
from tun3d.model.batch import collate
from tun3d.model.configs import CONFIG_NAMES


class Switch:
    """One settable library value: ``module.ATTRIBUTE`` or ``module.ATTRIBUTE[key]``."""

    def __init__(self, spec: str):
        name, _, key = spec.partition("[")
        module_name, _, self.attribute = name.rpartition(".")
        if not module_name or not self.attribute:
            raise ValueError(f"{spec!r}: expected package.module.ATTRIBUTE or ...ATTRIBUTE[key]")
        try:
            self.module = importlib.import_module(module_name)
        except ImportError as error:
            raise ValueError(f"{spec!r}: cannot import {module_name} ({error})") from None
        if not hasattr(self.module, self.attribute):
            raise ValueError(f"{spec!r}: {module_name} has no attribute {self.attribute}")
        self.key = None
        if key:
            if not key.endswith("]") or not isinstance(getattr(self.module, self.attribute), dict):
                raise ValueError(f"{spec!r}: [key] needs a dict attribute and a closing ]")
            self.key = key[:-1]
        self.name = spec
        self.original = self.get()

    def get(self):
        value = getattr(self.module, self.attribute)
        return value.get(self.key) if self.key is not None else value

    def set(self, value) -> None:
        if self.key is None:
            setattr(self.module, self.attribute, value)
        else:
            getattr(self.module, self.attribute)[self.key] = value

    def restore(self) -> None:
        self.set(self.original)


def parse_switch(text: str) -> tuple[Switch, list]:
    """``NAME=V1,V2,...`` -> (the switch, its values); ValueError naming what is wrong."""
    spec, sep, values = text.partition("=")
    if not sep or not values:
        raise ValueError(f"{text!r}: expected NAME=V1,V2,...")
    try:
        parsed = list(ast.literal_eval(f"({values},)"))
    except (ValueError, SyntaxError):
        raise ValueError(f"{text!r}: the values must be Python literals, e.g. 0,2 or True,False") from None
    if len(parsed) < 2:
        raise ValueError(f"{text!r}: give two values or more to compare")
    return Switch(spec.strip()), parsed


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.step_ab", description=__doc__.splitlines()[0],
                                epilog="\n".join(__doc__.splitlines()[2:]),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--switch", required=True, metavar="NAME=V1,V2,...",
                   help="the library value to set, and the values to alternate")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--config", default="scannet", choices=CONFIG_NAMES)
    p.add_argument("--batch", type=int, default=16, help="scenes per step (default 16)")
    p.add_argument("--points", type=int, default=100_000, help="points per generated scene")
    p.add_argument("--amp", choices=sorted(AMP_DTYPES), default="fp16",
                   help="autocast dtype on CUDA (default fp16; CPU steps run in fp32)")
    p.add_argument("--rounds", type=int, default=2, help="rounds over the settings (default 2)")
    p.add_argument("--repeats", type=int, default=5, help="timed steps per round and setting")
    args = p.parse_args(argv)
    try:
        switch, values = parse_switch(args.switch)
    except ValueError as error:
        p.error(f"--switch {error}")
    if args.batch < 1 or args.points < 100 or args.rounds < 1 or args.repeats < 1:
        p.error("--batch, --rounds and --repeats must be positive and --points at least 100")
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: no CUDA device here")

    scenes = [generate_scene(s, max_points=args.points) for s in range(min(args.batch, 4))]
    scenes = [scenes[i % len(scenes)] for i in range(args.batch)]
    model = TUN3D.from_config(args.config).to(device).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    amp = autocast(args.amp if device.type == "cuda" else None, device.type)
    collated = collate(scenes, model.config.voxel_size, device=device)

    def step(x):
        optimizer_step(lambda: surrogate_loss(head_outputs(model, x)), optimizer, amp)

    card = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({torch.get_num_threads()} threads)"
    print(f"{card}, {args.config}, batch {args.batch} x {args.points} points, "
          f"{args.amp if device.type == 'cuda' else 'fp32'}: {switch.name} = {', '.join(map(repr, values))}")
    print(f"\n| round | {switch.name} | step, maps built in it (ms) | step, maps built before (ms) | "
          f"full step (ms) | device time (ms) |\n|---|---|---|---|---|---|")
    try:
        for rnd in range(args.rounds):
            for value in values:
                switch.set(value)
                x = model._network_input(collated)
                step(x)  # this setting's kernels and maps: built before the timed steps
                built_in = median_p90(times_ms(lambda: step(model._network_input(collated)), device,
                                               args.repeats))
                built = median_p90(times_ms(lambda: step(x), device, args.repeats))
                full = median_p90(times_ms(lambda: step(model._network_input(
                    collate(scenes, model.config.voxel_size, device=device))), device, args.repeats))
                on_device = f"{device_ms(lambda: step(x), device, 2):.2f}" if device.type == "cuda" else "-"
                cells = [f"{m:.2f} (p90 {q:.2f})" for m, q in (built_in, built, full)]
                print(f"| {rnd} | {value!r} | {' | '.join(cells)} | {on_device} |", flush=True)
    finally:
        switch.restore()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
