"""A study as the commands run it: cells from the CLI's base settings, the run, its outputs.

``Study`` entries (the profile and every sweep, ``edgenav.profile.sweeps``) carry their own
behaviour: which cells they run, which parameter their table and plot are drawn against, their
figures and the paper's figures they stand beside. ``run`` does the rest the same way for all:
the results folder, the executor, Table 1's rows, the paired tests, the Parquet/CSV/JSON
outputs, the plots and the report.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from edgenav.model.variant_table import VARIANTS
from edgenav.profile import plots
from edgenav.profile.report import fmt, write_report
from edgenav.profile.spec import NANO, Cell, EmuSpec, EvalSpec, digest
from edgenav.profile.store import RunStore
from edgenav.profile.summary import (
    Budget,
    episode_table,
    json_row,
    paired_tests,
    row,
    step_table,
    summary_frame,
)

REFERENCE = "edgenav-qe"  # the row paired tests compare every other row with


@dataclass(frozen=True)
class Base:
    """What every cell of a study starts from (the command line)."""

    eval: EvalSpec
    emu: EmuSpec
    seeds: tuple[int, ...]
    budget: Budget = field(default_factory=Budget)

    @property
    def emus(self) -> tuple[EmuSpec, ...]:
        """The target pricing, and the nano the agent is (once if the target is the nano)."""
        return (self.emu,) if self.emu.arch == NANO else (self.emu, replace(self.emu, arch=NANO))

    def cell(self, label: str, params=None, emus=None, **changes) -> Cell:
        return Cell(label, replace(self.eval, **changes), emus or self.emus, params or {})


@dataclass(frozen=True)
class Study:
    name: str
    help: str
    cost: str  # what it runs, in words (navigation runs, emulations, training)
    cells: Callable[[Base], list[Cell]]
    figures: Callable  # (results, rows, plot_dir, base) -> [(png path, caption)]
    paper: Callable | None = None  # rows -> report blocks beside the paper's figures
    reference: str | None = REFERENCE


@dataclass
class Outcome:
    rows: list[dict]
    tests: list[dict]
    store: RunStore
    results: list


def run_id(study: Study, base: Base) -> str:
    return f"{study.name}-{digest(config(study, base))[:10]}"


def config(study: Study, base: Base) -> dict:
    return {
        "study": study.name,
        "eval": asdict(base.eval),
        "emu": asdict(base.emu),
        "seeds": list(base.seeds),
        "budget": asdict(base.budget),
    }


def run(study: Study, base: Base, executor, results_dir: Path, resume: bool, name=None):
    from edgenav.profile.study import run_study

    cfg = config(study, base)
    store = RunStore(Path(results_dir) / (name or run_id(study, base)), cfg, resume)
    results = run_study(study.cells(base), base.seeds, store, executor)
    rows = [row(r, base.budget) for r in results]
    tests = paired_tests(results, study.reference) if study.reference else []
    store.write_parquet("episodes.parquet", episode_table(results))
    store.write_parquet("steps.parquet", step_table(results))
    store.write_csv("summary.csv", summary_frame(rows))
    store.write_json(
        "summary.json",
        {"rows": rows, "paired_tests": tests, "config": cfg, "json": [json_row(r) for r in rows]},
    )
    outcome = Outcome(rows, tests, store, results)
    write_report(store, f"edgenav {study.name}", sections(study, base, outcome), cfg)
    return outcome


# ---- tables --------------------------------------------------------------------------------
HEADERS = (
    "row",
    "precision",
    "latency ms",
    "95% CI",
    "p95",
    "memory GB",
    "SR",
    "SR 95% CI",
    "SPL",
    "TFLOPS",
    "exit ratio",
    "mJ/step",
    "nano ms",
    "memory",
    "latency",
)


def table_rows(rows: list[dict]) -> tuple[list[str], list[list]]:
    """Table 1's columns (a sweep's row labels name its parameter): console and report."""
    out = []
    for r in rows:
        c, nav = r["cost"][r["target"]], r["navigation"]
        lat, sr = c["latency_ms"], nav["success_rate"]
        nano = r["cost"].get(NANO, c)["latency_ms"]["mean"]
        line = [
            r["name"],
            r["precision"],
            lat["mean"],
            _ci(lat["ci95"], 1),
            lat["p95"],
            c["peak_memory_gb"],
            sr["mean"],
            _ci(sr["ci95"], 3),
            nav["spl"]["mean"],
            c["achieved_tflops"],
            nav["exit_ratio"]["mean"],
            c["energy_mj_per_step"],
            nano,
            _verdict(r["meets"]["memory"]),
            _verdict(r["meets"]["latency"]),
        ]
        out.append(line)
    return list(HEADERS), out


def _ci(ci, digits: int) -> str:
    return f"{ci[0]:.{digits}f}-{ci[1]:.{digits}f}"


def _verdict(ok: bool) -> str:
    return "meets" if ok else "over"


def text_table(headers, rows) -> str:
    cells = [list(headers)] + [[fmt(c, 3) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    lines = [
        "  ".join(
            c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))
        )
        for r in cells
    ]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def headline(study: Study, base: Base, rows: list[dict]) -> str:
    e, v = base.emu, base.eval
    mode = rows[0]["cost"][rows[0]["target"]]["power_mode"] if rows else e.power_mode
    return (
        f"edgenav {study.name}: {len(rows)} rows x {v.episodes} {v.family} {v.split} "
        f"episodes x seeds {list(base.seeds)}; {e.arch} on {e.profile} {mode} ({e.runtime}, "
        f"CPU load {e.cpu_load:.0%}); budgets: memory <= {base.budget.memory_gb:g} GB, "
        f"mean latency <= {base.budget.latency_ms:g} ms"
    )


def tests_table(tests: list[dict]) -> tuple[list[str], list[list]]:
    headers = [
        "a",
        "b",
        "episodes",
        "SR only a / only b",
        "McNemar p",
        "SPL mean diff",
        "Wilcoxon p (SPL)",
        "latency mean diff ms",
        "Wilcoxon p (latency)",
    ]
    rows = [
        [
            t["a"],
            t["b"],
            t["episodes"],
            f"{t['success']['only_a']}/{t['success']['only_b']}",
            t["success"]["p"],
            t["spl"]["mean_diff"],
            t["spl"]["p"],
            t["latency_ms"]["mean_diff"],
            t["latency_ms"]["p"],
        ]
        for t in tests
    ]
    return headers, rows


def console(study: Study, base: Base, outcome: Outcome) -> str:
    lines = [headline(study, base, outcome.rows), "", text_table(*table_rows(outcome.rows))]
    if outcome.tests:
        lines += [
            "",
            "paired tests on the same episodes (exact McNemar for SR, Wilcoxon "
            "signed-rank for SPL and per-episode latency):",
            text_table(*tests_table(outcome.tests)),
        ]
    lines += ["", f"results: {outcome.store.root}/ (report.html, report.md, summary.csv)"]
    return "\n".join(lines)


def standard_figures(results, rows, folder: Path, base: Base) -> list[tuple[Path, str]]:
    """Latency CDF, SR-vs-latency Pareto front and exit-layer histograms."""
    arch = base.emu.arch
    return [
        (
            plots.latency_cdf(results, arch, folder / "latency_cdf.png"),
            f"Step latency CDF on {arch} per row",
        ),
        (plots.pareto(rows, folder / "pareto.png"), "SR vs mean latency"),
        (plots.exit_histogram(results, folder / "exit_layers.png"), "Exit layers per row"),
    ]


# ---- report --------------------------------------------------------------------------------
def floor_table(rows: list[dict]) -> tuple[list[str], list[list]]:
    headers = [
        "row",
        "arch",
        "math",
        "peak TFLOPS",
        "GFLOP full step",
        "compute ms full",
        "GFLOP mean step",
        "compute ms mean",
        "weights GB",
        "DRAM GB/s",
        "bytes ms",
        "floor ms (full)",
        "emulated mean ms",
    ]
    out = []
    for r in rows:
        for arch, c in r["cost"].items():
            f = c["floor"]
            out.append(
                [
                    r["name"],
                    arch,
                    f["math"],
                    f["peak_tflops"],
                    f["gflops_full_step"],
                    f["compute_ms_full"],
                    f["gflops_mean_step"],
                    f["compute_ms_mean"],
                    f["weights_gb"],
                    f["dram_gbs"],
                    f["bytes_ms_full"],
                    f["floor_ms_full"],
                    c["latency_ms"]["mean"],
                ]
            )
    return headers, out


def exit_contexts(results) -> tuple[list[str], list[list]]:
    """Where exits happen (the training issue's contexts), per row with exits."""
    from edgenav.model.evaluate import step_context

    headers = ["row", "context", "steps", "exit ratio", "mean exit layer"]
    out = []
    for res in results:
        s = res.steps
        if s["exit_layer"].nunique() < 2:
            continue
        ctx = [
            step_context(a, d, c)
            for a, d, c in zip(s.action, s.distance_to_goal, s.clearance, strict=True)
        ]
        full = s["exit_layer"].max()
        for name, g in s.assign(ctx=ctx).groupby("ctx", sort=False):
            out.append(
                [
                    res.cell.label,
                    name,
                    len(g),
                    float((g.exit_layer < full).mean()),
                    float(g.exit_layer.mean()),
                ]
            )
    return headers, out


def sections(study: Study, base: Base, outcome: Outcome) -> list:
    rows, results, root = outcome.rows, outcome.results, outcome.store.root
    figs = study.figures(results, rows, root / "plots", base)
    out = [
        (
            "Results",
            [
                ("p", headline(study, base, rows)),
                ("p", study.help + " " + study.cost),
                ("table", *table_rows(rows)),
            ],
        )
    ]
    if outcome.tests:
        out.append(
            (
                "Paired tests (same episodes)",
                [
                    (
                        "p",
                        "Exact McNemar test on success, Wilcoxon signed-rank on SPL and on each "
                        "episode's mean emulated latency; n = episodes both rows played.",
                    ),
                    ("table", *tests_table(outcome.tests)),
                ],
            )
        )
    out.append(("Figures", [("img", p, cap) for p, cap in figs]))
    if study.paper is not None:
        out.append(("Beside the paper", study.paper(rows)))
    out.append(
        (
            "Compute floor per row",
            [
                (
                    "p",
                    "No schedule beats FLOPs / dense peak of the variant's math, nor all weight "
                    "bytes / DRAM bandwidth (weights are read once per full-depth step).",
                ),
                ("table", *floor_table(rows)),
            ],
        )
    )
    ctx = exit_contexts(results)
    if ctx[1]:
        out.append(("Where exits happen", [("table", *ctx)]))
    return out


def variant_cells(base: Base, variants=tuple(VARIANTS)) -> list[Cell]:
    return [base.cell(v, variant=v) for v in variants]
