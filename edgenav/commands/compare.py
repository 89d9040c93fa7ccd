"""``edgenav compare``: which configuration meets my budget: a grid of emulate runs in one table.

The grid is variants (or precisions) x power modes x profiles; every cell is one ``edgenav
emulate`` run (``emulate.run`` on the namespace emulate's own parser gives those settings, so a
row equals the single command). Rows are sorted by p95 latency, with a verdict per budget given
(``--p95-ms``, ``--memory-gb``, ``--energy-mj``); a configuration that does not fit in memory
fails every budget. ``--exit-probs`` reaches the variants with an exit policy only (the others
run full depth, as ``mean_depth`` shows). The results folder gets summary.csv, summary.json
and plot.png (p95 vs peak memory, budget lines), each written atomically.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import itertools
import json
from dataclasses import dataclass
from pathlib import Path

from edgenav.commands import emulate
from edgenav.commands.args import comma_list
from edgenav.errors import EdgeNavError
from edgenav.model.variant_table import VARIANTS, get_variant
from orin_emu.atomic import atomic_path, atomic_write
from orin_emu.formats import FORMATS, get_format
from orin_emu.profile import load_profile

_names = comma_list(str, "names")
# emulate options a compare run passes through unchanged (the grid axes and per-run outputs
# such as --trace-out are compare's own)
PASSED = ("runtime", "workload", "prompt_tokens", "new_tokens", "steps", "exit_layers",
          "exit_probs", "depth_trace", "cpu_load", "ambient_c", "cooling", "clock_cap",
          "no_thermal", "thermal_start", "period_ms", "nf4_kernel", "ignore_memory",
          "seed")  # fmt: skip
# (option, row column, unit) for each budget; a row passes when its value is at most the budget
BUDGETS = (("p95_ms", "p95_ms", "ms"), ("memory_gb", "peak_memory_gb", "GB"),
           ("energy_mj", "energy_mj_per_step", "mJ"))  # fmt: skip
NO_FIT = "fail (does not fit)"


@dataclass(frozen=True)
class Cell:
    """One configuration of the grid."""

    variant: str | None
    precision: str | None
    profile: str
    power_mode: str | None

    @property
    def label(self) -> str:
        return self.variant or self.precision or "as stored"


def _emulate_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(add_help=False)
    emulate.add_arguments(parser)
    return parser


def grid(args: argparse.Namespace) -> list[Cell]:
    """The cells, checked up front (a bad name is one line before any run)."""
    if args.variants and args.precisions:
        raise EdgeNavError(
            "--variants and --precisions are alternatives: a variant fixes its precisions"
        )
    variants = [get_variant(v).name for v in args.variants or ()] or [None]
    precisions = [get_format(p).name for p in args.precisions or ()] or [None]
    if args.variants and not args.arch:
        raise EdgeNavError("--variants needs --arch (an export already carries its variant)")
    cells = []
    for profile, mode in itertools.product(args.profiles, args.power_modes or [None]):
        load_profile(profile).mode(mode)  # unknown profile or mode: one line naming the allowed
        for v, p in itertools.product(variants, precisions):
            cells.append(Cell(v, p, profile, mode))
    return cells


def cell_args(args: argparse.Namespace, cell: Cell) -> argparse.Namespace:
    """The namespace ``edgenav emulate`` parses for this cell's settings."""
    parser = _emulate_parser()
    ns = argparse.Namespace(**{a.dest: a.default for a in parser._actions})
    for key in (*PASSED, "arch", "onnx"):
        setattr(ns, key, getattr(args, key))
    ns.variant, ns.precision = cell.variant, cell.precision
    if cell.variant and not get_variant(cell.variant).exit_layers:
        ns.exit_probs = None  # --exit-probs is for the variants that exit; this one cannot
    ns.profile, ns.power_mode = cell.profile, cell.power_mode
    return ns


def _row(cell: Cell, summary: dict, budgets: dict[str, float]) -> dict:
    """One configuration's row; one that does not fit (not emulated) has no latency, depth or
    energy (None) and fails every budget."""
    mem = summary["memory"]
    latency = summary.get("latency_ms", {})
    row = {
        "config": cell.label,
        "profile": cell.profile,
        "power_mode": summary["inputs"]["power_mode"],
        "p95_ms": latency.get("p95"),
        "mean_ms": latency.get("mean"),
        "mean_depth": summary.get("mean_exit_layer"),
        "peak_memory_gb": summary["peak_memory_gb"],
        "fits": mem["fits"],
        "energy_mj_per_step": summary.get("energy_mj_per_step"),
        "parts": summary["inputs"].get("parts", {}),
    }
    for option, column, _ in BUDGETS:
        if option in budgets:
            passed = mem["fits"] and row[column] <= budgets[option]
            row[f"{option}_verdict"] = NO_FIT if not mem["fits"] else "pass" if passed else "fail"
    return row


def budgets_of(args: argparse.Namespace) -> dict[str, float]:
    out = {}
    for option, _, _ in BUDGETS:
        value = getattr(args, option)
        if value is None:
            continue
        if not 0 < value < float("inf"):  # also rejects NaN
            raise EdgeNavError(f"--{option.replace('_', '-')} {value}: must be a positive number")
        out[option] = value
    return out


def settings_hash(args: argparse.Namespace) -> str:
    """Short hash of everything that decides the results (not where they go)."""
    keys = ("arch", "onnx", "variants", "precisions", "profiles", "power_modes", *PASSED,
            *(b[0] for b in BUDGETS))  # fmt: skip
    text = json.dumps({k: getattr(args, k) for k in keys}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def compare(args: argparse.Namespace) -> dict:
    """Run the grid; the summary.json object (settings, budgets, rows sorted by p95)."""
    budgets = budgets_of(args)
    rows = []
    for cell in grid(args):
        result = emulate.run(cell_args(args, cell))
        rows.append(_row(cell, result.summary(), budgets))
    # by p95; the configurations that do not fit (no p95) last
    rows.sort(key=lambda r: (r["p95_ms"] is None, r["p95_ms"] or 0.0, r["config"], r["profile"],
                             r["power_mode"]))  # fmt: skip
    settings = {k: v for k, v in vars(args).items() if k not in ("func", "json", "debug")}
    return {"settings": settings, "budgets": budgets, "rows": rows}


def _columns(result: dict) -> list[str]:
    return [k for k in result["rows"][0] if k != "parts"]


def table(result: dict) -> str:
    """Plain-text table, one row per configuration."""
    cols = _columns(result)
    cells = [cols] + [[_fmt(r[c]) for c in cols] for r in result["rows"]]
    widths = [max(len(row[i]) for row in cells) for i in range(len(cols))]
    return "\n".join(
        "  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) for row in cells
    )


def _fmt(value) -> str:
    if value is None:  # not emulated: the configuration does not fit
        return "-"
    return f"{value:.2f}" if isinstance(value, float) else str(value)


def write_results(result: dict, out: Path) -> list[Path]:
    """summary.csv, summary.json and plot.png under ``out`` (each lands whole or not at all)."""
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=_columns(result), extrasaction="ignore")
    writer.writeheader()
    writer.writerows(result["rows"])
    paths = [
        atomic_write(out / "summary.csv", buf.getvalue()),
        atomic_write(out / "summary.json", json.dumps(result, indent=1, default=str) + "\n"),
    ]
    return [*paths, _plot(result, out / "plot.png")]


def _plot(result: dict, path: Path) -> Path:
    """p95 latency against peak memory, one labelled point per row, budget lines dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r in (r for r in result["rows"] if r["p95_ms"] is not None):  # not fitting: no p95
        ax.scatter(r["peak_memory_gb"], r["p95_ms"], marker="o" if r["fits"] else "x")
        label = f"{r['config']} {r['profile'].removeprefix('jetson-')} {r['power_mode']}"
        ax.annotate(label, (r["peak_memory_gb"], r["p95_ms"]), fontsize=7)
    budgets = result["budgets"]
    if "p95_ms" in budgets:
        ax.axhline(budgets["p95_ms"], linestyle="--", color="red", label="p95 budget")
    if "memory_gb" in budgets:
        ax.axvline(budgets["memory_gb"], linestyle="--", color="blue", label="memory budget")
    if budgets.keys() & {"p95_ms", "memory_gb"}:
        ax.legend(fontsize=8)
    ax.set(xlabel="peak memory (GB)", ylabel="p95 latency (ms)", title="edgenav compare")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return path


def _main(args: argparse.Namespace) -> int:
    result = compare(args)
    out = Path(args.out or f"results/compare-{settings_hash(args)}")
    write_results(result, out)
    if args.json:
        print(json.dumps(result, default=str))
    else:
        print(table(result))
        print(f"written to {out}/ (summary.csv, summary.json, plot.png)")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--arch", help="built-in architecture name or a config.json path")
    src.add_argument("--onnx", help="an ONNX graph or an `edgenav export` folder/manifest.json")
    grid_ = p.add_argument_group("the grid (comma-separated; every combination is one run)")
    grid_.add_argument("--variants", type=_names, help=f"variants: {', '.join(VARIANTS)}")
    grid_.add_argument("--precisions", type=_names, help=f"formats: {', '.join(FORMATS.names())}")
    grid_.add_argument("--profiles", type=_names, required=True, help="profile names or .toml")
    grid_.add_argument("--power-modes", type=_names, help="nvpmodel modes (default: profile's)")
    budget = p.add_argument_group("budgets (a verdict column each)")
    budget.add_argument("--p95-ms", type=float, help="p95 latency budget, ms")
    budget.add_argument("--memory-gb", type=float, help="peak memory budget, GB")
    budget.add_argument("--energy-mj", type=float, help="energy budget per step, mJ")
    p.add_argument("--out", help="results folder (default: results/compare-<settings hash>)")
    p.add_argument("--json", action="store_true", help="print summary.json's object")
    runs = p.add_argument_group("every run (as `edgenav emulate`)")
    for action in _emulate_parser()._actions:  # emulate's own definitions, help and defaults
        if action.dest in PASSED:
            runs._add_action(action)


def register(sub) -> None:
    p = sub.add_parser(
        "compare",
        help="compare variants/precisions/power modes/profiles against budgets",
        description=__doc__.splitlines()[0],
        epilog="example: edgenav compare --arch openvla-7b --variants fp16,edgenav-qe "
        "--profiles jetson-orin-nx-16gb --power-modes 25W --workload nav-step --steps 20 "
        "--p95-ms 100 --memory-gb 12",
    )
    add_arguments(p)
    p.set_defaults(func=_main)
