"""``edgenav emulate``: run a model on an emulated Jetson and report latency, memory and energy.

``--arch`` exports the architecture's segment graphs without weights with the action heads
nav-step needs (``edgenav.export.arch.export_arch``, cached by content; a warm cache imports no
torch); ``--onnx`` emulates any single graph or an export's folder. orin_emu does the rest from
the ONNX files alone.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

from edgenav.commands.args import comma_list
from edgenav.errors import EdgeNavError
from edgenav.model.variant_table import VARIANTS, get_variant
from orin_emu.formats import FORMATS
from orin_emu.report import NoFit
from orin_emu.runtime import NF4_KERNELS, RUNTIMES
from orin_emu.workload import DEFAULT_STEPS, WORKLOADS

if TYPE_CHECKING:
    from orin_emu.breakdown import StepBreakdown
    from orin_emu.report import RunResult


_int_list = comma_list(int, "integers")
_float_list = comma_list(float, "numbers")


def _variant(args: argparse.Namespace):
    """The --variant's table entry (None without one); it fixes precisions and exits."""
    name = getattr(args, "variant", None)
    if name is None:
        return None
    for flag, given in (("--onnx", args.onnx), ("--precision", args.precision),
                        ("--exit-layers", args.exit_layers)):  # fmt: skip
        if given:
            raise EdgeNavError(
                f"--variant {name} sets the precision map and the exits of an --arch; it "
                f"cannot be combined with {flag} (an export carries its variant's already)"
            )
    return get_variant(name)


def _exit_layers(args: argparse.Namespace) -> tuple[int, ...]:
    """Exit heads to export: the --variant's, --exit-layers, else the exits a --depth-trace
    visits."""
    from edgenav.arch.config import load_arch
    from orin_emu.workload import read_depth_trace

    variant = _variant(args)
    if variant is not None:
        return variant.exit_layers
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
    from edgenav.model.exit_mix import measured_exit_mix

    model = SegmentedModel.load(export_arch(args.arch, _exit_layers(args)))
    variant = _variant(args)
    if variant is None:
        return model
    mix = measured_exit_mix(variant.name, model.manifest.exit_layers)
    return model.with_precisions(variant.precision_map).with_exit_mix(mix)


def parts(model, cfg) -> dict[str, str]:
    """Which parts are priced in which format (vision towers, embeddings, decoder, heads)."""
    from orin_emu.precision_map import parts as by_part

    roles = {s.name: s.role for s in model.manifest.segments}
    return by_part(model.formats(cfg.precision, cfg.runtime), roles)


def inputs_echo(args: argparse.Namespace, model, mode: str, cfg=None) -> dict:
    keys = (
        "arch",
        "variant",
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
        "thermal_start",
        "period_ms",
        "nf4_kernel",
        "ignore_memory",
        "seed",
    )
    echo = {k: getattr(args, k, None) for k in keys}
    if cfg is not None and hasattr(model, "formats"):
        echo["parts"] = parts(model, cfg)
    echo |= {
        "power_mode": mode,
        "thermal": not args.no_thermal,
        "model": model.manifest.model,
        "precision": args.precision or model.manifest.precision,  # what was priced
    }
    return {k: list(v) if isinstance(v, tuple) else v for k, v in echo.items()}


def run(args: argparse.Namespace) -> RunResult | NoFit:
    """Build the plan and the config from parsed arguments and emulate (shared with tests)."""
    from orin_emu.formats import get_format
    from orin_emu.profile import load_profile
    from orin_emu.runtime import get_runtime
    from orin_emu.sim import SimConfig, run_workload
    from orin_emu.workload import WorkloadOptions, check_options

    if args.workload == "single-pass" and not args.onnx:
        raise EdgeNavError("--workload single-pass needs --onnx PATH (one forward of a graph)")
    # a --variant's exits where --exit-probs says how often steps leave there (as an export)
    exits = tuple(args.exit_layers or ())
    if _variant(args) and args.exit_probs:
        exits = _exit_layers(args)
        if not exits:
            raise EdgeNavError(
                f"--variant {args.variant} has no exit policy (it runs full depth); "
                "drop --exit-probs"
            )
    if args.exit_probs and not exits:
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
        thermal_start=args.thermal_start,
        period_ms=args.period_ms,
        seed=args.seed,
        ignore_memory=args.ignore_memory,
    )
    opts = WorkloadOptions(
        steps=args.steps,
        prompt_tokens=args.prompt_tokens,
        new_tokens=args.new_tokens,
        exit_layers=exits,
        exit_probs=tuple(args.exit_probs or ()),
        depth_trace=args.depth_trace,
        seed=args.seed,
    )
    check_options(opts)  # before the (slow, cached) export
    model = load_model(args)
    fallback = _fallback_ops(model, args.strict_ops)
    echo = inputs_echo(args, model, mode.name, cfg)
    result = run_workload(
        model,
        args.workload,
        opts,
        cfg,
        trace_out=args.trace_out,
        trace_steps=args.trace_steps,
        inputs=echo,
        samples=args.samples,
        breakdown=args.breakdown,
    )
    result.fallback_ops = fallback
    return result


def _fallback_ops(model, strict: bool) -> dict[str, int]:
    """Op -> nodes the memory-bound fallback prices; ``strict``: the first one is an error."""
    from orin_emu.ops import unpriced_error

    found = model.fallback_ops()
    if strict and found:
        graph, node, op = found[0]
        raise EdgeNavError(f"{graph}: {unpriced_error(op, node)}")
    return dict(Counter(op for _, _, op in found))


def _si(value: float, unit: str) -> str:
    """1.2e9 -> '1.20 G<unit>' (table columns stay narrow over nine decades)."""
    for scale, prefix in ((1e12, "T"), (1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(value) >= scale:
            return f"{value / scale:.2f} {prefix}{unit}"
    return f"{value:.0f} {unit}"


def _intensity(x: float) -> str:
    return "inf" if x == float("inf") else f"{x:.1f}"


COST_COLUMNS = (
    f"{'FLOPs':>11}  {'bytes':>10}  {'FLOP/B':>7}  {'bound':<7}  {'time ms':>8}  {'share':>6}"
)


def _cost_cells(x) -> str:
    """The cost columns of a kernel or layer row (``COST_COLUMNS``)."""
    return (
        f"{_si(x.flops, 'FLOP'):>11}  {_si(x.bytes, 'B'):>10}  {_intensity(x.intensity):>7}  "
        f"{x.bound:<7}  {x.time_s * 1e3:>8.3f}  {x.share:>6.1%}"
    )


def breakdown_table(bd: StepBreakdown, top: int | None = None) -> str:
    """Per-layer then per-kernel rows of one step (the ``top`` slowest kernels, or all)."""
    roofs = ", ".join(f"{d} {v / 1e12:.1f}" for d, v in bd.peak_flops_per_s.items())
    head = (
        f"one full-depth step at {bd.clock_mhz:.0f} MHz: GPU time {bd.gpu_s * 1e3:.3f} ms "
        f"(peak tera-ops/s: {roofs}; DRAM {bd.dram_bytes_per_s / 1e9:.0f} GB/s)"
    )
    lines = [head, "", f"{'layer':<24}  {'kernels':>7}  {COST_COLUMNS}"]
    for x in bd.layers():
        where = x.segment + ("" if x.layer is None else f" L{x.layer}")
        lines.append(f"{where:<24}  {x.kernels:>7}  {_cost_cells(x)}")
    kernels = sorted(bd.kernels, key=lambda k: -k.time_s)[:top] if top else bd.kernels
    title = f"kernel ({len(kernels)} slowest of {len(bd.kernels)})" if top else "kernel"
    lines += ["", f"{title:<32}  {'node':<20}  {COST_COLUMNS}"]
    lines += [f"{k.name:<32}  {k.node[:20]:<20}  {_cost_cells(k)}" for k in kernels]
    return "\n".join(lines)


def plot_roofline(bd: StepBreakdown, path: str) -> None:
    """Kernels as points (intensity, achieved FLOP/s) under the compute roofs and DRAM slope."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    pts = [k for k in bd.kernels if 0 < k.bytes and k.flops > 0 and k.time_s > 0]
    if not pts:
        raise EdgeNavError(f"--plot {path}: the step has no kernel with both FLOPs and bytes")
    x = np.array([k.intensity for k in pts])
    y = np.array([k.flops / k.time_s for k in pts])
    lo, hi = min(x.min(), 0.1) / 2, max(x.max(), 1e4) * 2
    grid = np.geomspace(lo, hi, 200)
    fig, ax = plt.subplots(figsize=(7, 5))
    for pipe, peak in bd.peak_flops_per_s.items():
        ax.plot(grid, np.minimum(peak, grid * bd.dram_bytes_per_s), lw=1, label=f"{pipe} roof")
    for bound, marker in (("compute", "o"), ("memory", "s")):
        sel = np.array([k.bound == bound for k in pts])
        if sel.any():
            ax.scatter(x[sel], y[sel], s=12, marker=marker, alpha=0.6, label=f"{bound}-bound")
    ax.set(xscale="log", yscale="log", xlabel="arithmetic intensity (FLOP / DRAM byte)")
    ax.set(ylabel="achieved FLOP/s", title=f"roofline, one step at {bd.clock_mhz:.0f} MHz")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", lw=0.3)
    try:
        fig.savefig(path, dpi=120)
    except OSError as err:
        raise EdgeNavError(f"--plot {path}: cannot write: {err.strerror or err}") from None
    finally:
        plt.close(fig)


BREAKDOWN_TOP = 25  # kernels in the text table (the JSON has them all)
# Exit status of a configuration that does not fit in the module's memory (nothing emulated);
# 0 is a run, 1 a budget breach (`edgenav check`), 2 bad input (edgenav.cli).
EXIT_NO_FIT = 3


def _main(args: argparse.Namespace) -> int:
    if args.samples and not args.json:
        raise EdgeNavError("--samples adds per-step latencies to --json; give --json too")
    if args.plot and not args.breakdown:
        raise EdgeNavError("--plot draws the --breakdown's roofline; give --breakdown too")
    if args.plot and not str(args.plot).lower().endswith(".png"):
        raise EdgeNavError(f"--plot {args.plot}: expected a .png file name")
    result = run(args)
    if isinstance(result, NoFit):  # a real module fails to load it: no figures to report
        print(json.dumps(result.summary()) if args.json else result.table())
        return EXIT_NO_FIT
    if args.plot:
        plot_roofline(result.breakdown, args.plot)
    if args.json:
        print(json.dumps(result.summary(samples=args.samples)))
        return 0
    print(result.table())
    if args.breakdown:
        print()
        print(breakdown_table(result.breakdown, BREAKDOWN_TOP))
    if args.plot:
        print(f"roofline plot written to {args.plot}")
    if args.trace_out:
        steps = "step 0" if args.trace_steps == 1 else f"steps 0-{args.trace_steps - 1}"
        print(f"trace of {steps} written to {args.trace_out}")
    return 0


def _choices(names) -> str:
    return ", ".join(names)


def _profiles_epilog() -> str:
    """Each shipped profile's power modes and cooling keys: they depend on the profile, so they
    are listed here rather than as argparse choices."""
    from orin_emu.profile import list_profiles, load_profile

    lines = ["profiles (--profile), their --power-mode and --cooling values:"]
    for name in list_profiles():
        prof = load_profile(name)
        th = prof.thermal
        lines.append(
            f"  {name}: modes {_choices(prof.power_modes)} (default {prof.default_power_mode});"
            f" cooling {_choices(th.r_c_per_w)} (default {th.default_cooling})"
        )
    return "\n".join(lines)


def _workloads_epilog() -> str:
    lines = ["workloads (--workload):"]
    lines += [f"  {w.name}: {w.description}" for w in WORKLOADS]
    return "\n".join(lines)


EXAMPLES = """examples:
  edgenav emulate --arch openvla-7b --precision nf4 --profile jetson-agx-orin-32gb \\
      --workload nav-step --exit-layers 6,12,18 --exit-probs 0.3,0.1,0.05
  edgenav emulate --arch openvla-7b --precision nf4 --profile jetson-orin-nx-16gb \\
      --power-mode 25W --workload nav-step --ambient-c 45 --cooling passive --steps 200 \\
      --thermal-start steady
  edgenav emulate --onnx model.onnx --profile jetson-orin-nano-8gb --workload single-pass \\
      --breakdown --plot roofline.png --trace-out trace.json --trace-steps 3"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--arch", help="built-in architecture name or a config.json path")
    src.add_argument(
        "--onnx", help="any ONNX graph (one segment), or an `edgenav export` folder/manifest.json"
    )
    p.add_argument(
        "--variant",
        choices=list(VARIANTS),
        default=None,
        help="with --arch: price that variant (its precision map: FP16 vision towers, "
        "projectors, embeddings and heads, quantized decoder linears; its exit heads)",
    )
    p.add_argument(
        "--precision",
        choices=FORMATS.names(),
        default=None,
        help="stored weight format; choices: %(choices)s (default: as the graph stores it)",
    )
    p.add_argument(
        "--strict-ops",
        action="store_true",
        help="refuse a graph with an op that has no cost function (default: price it by the "
        "memory-bound fallback and count it in the report)",
    )
    p.add_argument(
        "--profile", required=True, help="Jetson profile name (listed below) or a .toml path"
    )
    p.add_argument(
        "--power-mode",
        default=None,
        help="nvpmodel mode; the profile's modes are listed below (default: the profile's)",
    )
    p.add_argument(
        "--runtime",
        choices=RUNTIMES.names(),
        default="tensorrt",
        help="inference runtime; choices: %(choices)s (default: %(default)s)",
    )
    p.add_argument(
        "--workload",
        choices=WORKLOADS.names(),
        required=True,
        help="what one step runs; choices: %(choices)s (explained below)",
    )
    p.add_argument(
        "--prompt-tokens",
        type=int,
        default=None,
        help="prompt length of llm-decode / sequence of single-pass (default: the workload's)",
    )
    p.add_argument(
        "--new-tokens",
        type=int,
        default=None,
        help="tokens decoded per step (llm-decode; default: the workload's)",
    )
    p.add_argument(
        "--steps", type=int, default=DEFAULT_STEPS, help="steps to emulate (default: %(default)s)"
    )
    depth = p.add_argument_group("variable depth (nav-step)")
    depth.add_argument(
        "--exit-layers",
        type=_int_list,
        default=None,
        help="early-exit layers, e.g. 6,12,18 (default: none, full depth)",
    )
    depth.add_argument(
        "--exit-probs",
        type=_float_list,
        default=None,
        help="fraction of steps leaving at each exit, e.g. 0.3,0.1,0.05 (default: none)",
    )
    depth.add_argument(
        "--depth-trace",
        default=None,
        help="file with one exit layer per step per line, instead of --exit-probs",
    )
    p.add_argument(
        "--cpu-load",
        type=float,
        default=0.0,
        help="background CPU utilisation 0..1 (default: %(default)s)",
    )
    p.add_argument(
        "--ambient-c", type=float, default=None, help="ambient temperature C (default: profile's)"
    )
    p.add_argument(
        "--cooling",
        default=None,
        help="cooling solution, one of the profile's keys listed below (default: profile's)",
    )
    p.add_argument(
        "--clock-cap",
        type=float,
        default=1.0,
        help="fixed GPU clock cap, fraction of max 0.05..1 (default: %(default)s)",
    )
    p.add_argument(
        "--no-thermal", action="store_true", help="no thermal model / DVFS (default: modelled)"
    )
    p.add_argument(
        "--thermal-start",
        type=_thermal_start,
        default="cold",
        metavar="cold|steady|C",
        help="thermal state at step 0: cold (ambient), steady (where the workload's mean power "
        "settles, throttled if it throttles: a long mission in a short run) or a die/heatsink "
        "temperature in C (default: %(default)s)",
    )
    p.add_argument(
        "--period-ms",
        type=float,
        default=None,
        help="control period in ms; misses are counted (default: steps back to back)",
    )
    p.add_argument(
        "--nf4-kernel",
        choices=NF4_KERNELS,
        default="bnb",
        help="how NF4 GEMMs run; choices: %(choices)s (default: %(default)s)",
    )
    p.add_argument(
        "--ignore-memory",
        action="store_true",
        help="emulate a configuration that does not fit in the module's memory anyway (default: "
        f"report 'does not fit' and exit {EXIT_NO_FIT})",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument(
        "--samples",
        action="store_true",
        help="with --json: add latency_samples_ms, every step's latency (8 bytes a step)",
    )
    p.add_argument(
        "--trace-out", default=None, help="write a Chrome/Perfetto trace (ui.perfetto.dev) here"
    )
    p.add_argument(
        "--trace-steps",
        type=_positive_int,
        default=1,
        help="steps the trace covers, from step 0 (default: %(default)s)",
    )
    p.add_argument(
        "--breakdown",
        action="store_true",
        help="per-kernel and per-layer roofline table of one full-depth step (and in --json)",
    )
    p.add_argument(
        "--plot",
        default=None,
        metavar="FILE.png",
        help="with --breakdown: write a roofline plot of the step's kernels",
    )


def _thermal_start(text: str) -> str | float:
    """--thermal-start: a THERMAL_STARTS name or a temperature (the range is SimConfig's check)."""
    from orin_emu.power import THERMAL_STARTS

    if text in THERMAL_STARTS:
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected {', '.join(THERMAL_STARTS)} or a temperature in C"
        ) from None


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a positive integer")
    return value


def register(sub) -> None:
    p = sub.add_parser(
        "emulate",
        help="emulate a model on a Jetson Orin profile",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join((_workloads_epilog(), _profiles_epilog(), EXAMPLES)),
    )
    add_arguments(p)
    p.set_defaults(func=_main)
