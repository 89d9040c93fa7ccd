"""``edgenav emulate``: run a model on an emulated Jetson and report latency, memory and energy.

``--arch`` exports the architecture's segment graphs without weights with the action heads
nav-step needs (``edgenav.export.arch.export_arch``, cached by content; a warm cache imports no
torch); ``--onnx`` emulates any single graph or an export's folder. orin_emu does the rest from
the ONNX files alone.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from edgenav.commands.args import comma_list
from edgenav.errors import EdgeNavError
from orin_emu.formats import FORMATS
from orin_emu.runtime import NF4_KERNELS, RUNTIMES
from orin_emu.workload import DEFAULT_STEPS, WORKLOADS

if TYPE_CHECKING:
    from orin_emu.report import RunResult


_int_list = comma_list(int, "integers")
_float_list = comma_list(float, "numbers")


def _exit_layers(args: argparse.Namespace) -> tuple[int, ...]:
    """Exit heads to export: --exit-layers, else the exits a --depth-trace visits."""
    from edgenav.arch.config import load_arch
    from orin_emu.workload import read_depth_trace

    if args.exit_layers or not args.depth_trace:
        return tuple(args.exit_layers or ())
    cfg = load_arch(args.arch)
    depth = (getattr(cfg, "text", None) or cfg).num_hidden_layers
    return tuple(sorted({int(v) for v in read_depth_trace(args.depth_trace, depth)} - {depth}))


def load_model(args: argparse.Namespace):
    from orin_emu.segments import SegmentedModel

    if args.onnx:  # a single graph, or an export's segment folder / manifest.json
        path = Path(args.onnx)
        if path.is_dir() or path.name == "manifest.json":
            return SegmentedModel.load(path)
        return SegmentedModel.from_onnx(path)
    from edgenav.model.arch_export import export_arch

    return SegmentedModel.load(export_arch(args.arch, _exit_layers(args)))


def inputs_echo(args: argparse.Namespace, model, mode: str) -> dict:
    keys = (
        "arch",
        "onnx",
        "precision",
        "profile",
        "runtime",
        "workload",
        "prompt_tokens",
        "new_tokens",
        "steps",
        "exit_layers",
        "exit_probs",
        "depth_trace",
        "cpu_load",
        "ambient_c",
        "cooling",
        "clock_cap",
        "period_ms",
        "nf4_kernel",
        "seed",
    )
    echo = {k: getattr(args, k) for k in keys}
    echo |= {
        "power_mode": mode,
        "thermal": not args.no_thermal,
        "model": model.manifest.model,
        "precision": args.precision or model.manifest.precision,  # what was priced
    }
    return {k: list(v) if isinstance(v, tuple) else v for k, v in echo.items()}


def run(args: argparse.Namespace) -> RunResult:
    """Build the plan and the config from parsed arguments and emulate (shared with tests)."""
    from orin_emu.formats import get_format
    from orin_emu.profile import load_profile
    from orin_emu.runtime import get_runtime
    from orin_emu.sim import SimConfig, run_workload
    from orin_emu.workload import WorkloadOptions, check_options

    if args.workload == "single-pass" and not args.onnx:
        raise EdgeNavError("--workload single-pass needs --onnx PATH (one forward of a graph)")
    if args.exit_probs and not args.exit_layers:
        raise EdgeNavError("--exit-probs needs --exit-layers")
    profile = load_profile(args.profile)
    mode = profile.mode(args.power_mode)
    cfg = SimConfig(
        profile=profile,
        power_mode=mode.name,
        runtime=get_runtime(args.runtime),
        precision=get_format(args.precision) if args.precision else None,
        nf4_kernel=args.nf4_kernel,
        cpu_load=args.cpu_load,
        ambient_c=args.ambient_c,
        cooling=args.cooling,
        clock_cap=args.clock_cap,
        thermal=not args.no_thermal,
        period_ms=args.period_ms,
        seed=args.seed,
    )
    opts = WorkloadOptions(
        steps=args.steps,
        prompt_tokens=args.prompt_tokens,
        new_tokens=args.new_tokens,
        exit_layers=tuple(args.exit_layers or ()),
        exit_probs=tuple(args.exit_probs or ()),
        depth_trace=args.depth_trace,
        seed=args.seed,
    )
    check_options(opts)  # before the (slow, cached) export
    model = load_model(args)
    echo = inputs_echo(args, model, mode.name)
    return run_workload(
        model, args.workload, opts, cfg, trace_out=args.trace_out, inputs=echo, samples=args.samples
    )


def _main(args: argparse.Namespace) -> int:
    if args.samples and not args.json:
        raise EdgeNavError("--samples adds per-step latencies to --json; give --json too")
    result = run(args)
    if args.json:
        print(json.dumps(result.summary(samples=args.samples)))
    else:
        print(result.table())
        if args.trace_out:
            print(f"trace of step 0 written to {args.trace_out}")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--arch", help="built-in architecture name or a config.json path")
    src.add_argument(
        "--onnx", help="any ONNX graph (one segment), or an `edgenav export` folder/manifest.json"
    )
    p.add_argument(
        "--precision",
        choices=FORMATS.names(),
        default=None,
        help="stored weight format (default: as the graph stores it)",
    )
    p.add_argument("--profile", required=True, help="profile name (profiles/) or a .toml path")
    p.add_argument("--power-mode", default=None, help="nvpmodel mode name (default: profile's)")
    p.add_argument("--runtime", choices=RUNTIMES.names(), default="tensorrt")
    p.add_argument("--workload", choices=WORKLOADS.names(), required=True)
    p.add_argument("--prompt-tokens", type=int, default=None)
    p.add_argument("--new-tokens", type=int, default=None)
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS, help="steps to emulate")
    depth = p.add_argument_group("variable depth (nav-step)")
    depth.add_argument("--exit-layers", type=_int_list, default=None, help="e.g. 6,12,18")
    depth.add_argument(
        "--exit-probs",
        type=_float_list,
        default=None,
        help="fraction of steps leaving at each exit, e.g. 0.3,0.1,0.05",
    )
    depth.add_argument("--depth-trace", default=None, help="file: one exit layer per step per line")
    p.add_argument("--cpu-load", type=float, default=0.0, help="background CPU utilisation 0..1")
    p.add_argument("--ambient-c", type=float, default=None)
    p.add_argument("--cooling", default=None, help="cooling solution (profile's r_c_per_w keys)")
    p.add_argument("--clock-cap", type=float, default=1.0, help="fixed GPU clock cap, 0..1 of max")
    p.add_argument("--no-thermal", action="store_true", help="no thermal model / DVFS")
    p.add_argument(
        "--period-ms", type=float, default=None, help="control period (default: back to back)"
    )
    p.add_argument("--nf4-kernel", choices=NF4_KERNELS, default="bnb")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--samples",
        action="store_true",
        help="with --json: add latency_samples_ms, every step's latency (8 bytes a step)",
    )
    p.add_argument("--trace-out", default=None, help="write a Chrome/Perfetto trace of step 0")


def register(sub) -> None:
    p = sub.add_parser(
        "emulate",
        help="emulate a model on a Jetson Orin profile",
        description=__doc__.splitlines()[0],
    )
    add_arguments(p)
    p.set_defaults(func=_main)
