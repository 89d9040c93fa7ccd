"""The studies: ``PROFILE`` (Table 1) and the registry ``SWEEPS`` of the paper's other studies.

Each entry builds its cells from the command line's base settings and names its parameter,
figures and the paper's numbers it stands beside; ``edgenav sweep``'s choices and help are read
from the registry. Adding a study is one ``SWEEPS.register(Study(...))`` here.
"""

from __future__ import annotations

import math
from dataclasses import replace

from edgenav.env.floorplan import FAMILIES
from edgenav.model.exits import MAX_ENTROPY
from edgenav.model.variant_table import VARIANTS
from edgenav.profile import lora, paper, plots
from edgenav.profile.spec import Cell, folder_id
from edgenav.profile.studies import Base, Study, standard_figures, variant_cells
from orin_emu.registry import Registry

TAUS = (0.05, 0.1, 0.25, 0.4, 0.55, 0.7, 0.85, 1.0, 1.15, round(MAX_ENTROPY, 4))  # nats
EXIT_SETS = ((6,), (12,), (6, 18), (6, 12, 18))
CPU_LOADS = (0.0, 0.3, 0.5, 0.7, 0.9)
HOT_C = 45.0  # a hot enclosure (the modules are rated to 85 C ambient at industrial grade)
QE = "edgenav-qe"


def _curves(param: str, title: str):
    def figures(results, rows, folder, base):
        curve = (plots.curves(rows, param, folder / f"{param}.png", title), title)
        return [*standard_figures(results, rows, folder, base), curve]

    return figures


def _paper_table(headers, rows, note: str) -> list:
    return [("p", f"Paper ({paper.SOURCE}): {note}"), ("table", headers, rows)]


# ---- profile: Table 1 ------------------------------------------------------------------------
def _table1_paper(rows: list[dict]) -> list:
    out = []
    for r in rows:
        p = paper.TABLE1.get(r["variant"])
        if p is None:
            continue
        c, nav = r["cost"][r["target"]], r["navigation"]
        out.append(
            [
                r["name"],
                p[0],
                p[1],
                c["latency_ms"]["mean"],
                c["floor"]["floor_ms_full"],
                p[3],
                c["peak_memory_gb"],
                p[4],
                100 * nav["success_rate"]["mean"],
                p[5],
                nav["spl"]["mean"],
                p[6],
                c["achieved_tflops"],
                paper.explain(r["variant"], c),
            ]
        )
    headers = [
        "row",
        "paper precision",
        "paper ms",
        "ours ms",
        "floor ms (full step)",
        "paper GB",
        "ours GB",
        "paper SR %",
        "ours SR %",
        "paper SPL",
        "ours SPL",
        "paper TFLOPS",
        "ours TFLOPS",
        "why they differ",
    ]
    notes = [("p", n) for n in paper.CONSISTENCY]
    ours = f"ours: {rows[0]['target']} on {rows[0]['device']}" if rows else ""
    nav = (
        "Navigation is this project's nano LAM in its embedded ObjectNav environment, the "
        "paper's a 7B model on Habitat/MP3D: compare SR drops between variants, not levels."
    )
    return [
        *_paper_table(
            headers,
            out,
            f"{paper.PAPER_EPISODES} episodes, OpenVLA-7B on AGX Orin 32GB MAXN; {ours}.",
        ),
        ("p", nav),
        *notes,
    ]


PROFILE = Study(
    "profile",
    "The seven variants on the same episodes, every step's exit layer priced on the emulated "
    "Jetson (the target architecture and the nano that navigated).",
    "Cost: seven navigation runs and fourteen emulations per seed.",
    variant_cells,
    standard_figures,
    _table1_paper,
)

SWEEPS: Registry[Study] = Registry("sweep")


# ---- tau -------------------------------------------------------------------------------------
def _tau_cells(base: Base) -> list[Cell]:
    return [base.cell(f"tau {t:g}", {"tau": t}, variant=QE, tau=t) for t in TAUS]


def _tau_paper(rows) -> list:
    body = [[k, *v] for k, v in paper.TAU.items()]
    return _paper_table(
        ["point", "tau", "latency ms", "SR %", "exit ratio"],
        body,
        "the tau points it reports (None: not given).",
    )


SWEEPS.register(
    Study(
        "tau",
        "EdgeNav-QE's entropy threshold from 0.05 nats to ln 4: exit ratio, latency, SR.",
        f"Cost: {len(TAUS)} navigation runs of edgenav-qe per seed.",
        _tau_cells,
        _curves("tau", "tau curves"),
        _tau_paper,
        reference=None,
    )
)


# ---- exits -----------------------------------------------------------------------------------
def _exit_cells(base: Base) -> list[Cell]:
    return [
        base.cell(",".join(map(str, e)), {"exits": ",".join(map(str, e))}, variant=QE, exits=e)
        for e in EXIT_SETS
    ]


def _exits_paper(rows) -> list:
    body = [[",".join(map(str, k)), *v] for k, v in paper.EXITS.items()]
    return _paper_table(
        ["exit layers", "latency ms", "SR %", "exit ratio"],
        body,
        "exit-layer sets (heads retrained per set there; here the trained "
        "heads, the others switched off).",
    )


SWEEPS.register(
    Study(
        "exits",
        "Which exit heads EdgeNav-QE may leave at: {6}, {12}, {6,18}, {6,12,18}.",
        f"Cost: {len(EXIT_SETS)} navigation runs of edgenav-qe per seed.",
        _exit_cells,
        _curves("exits", "exit-layer sets"),
        _exits_paper,
        reference="6,12,18",
    )
)


# ---- lora-rank -------------------------------------------------------------------------------
def _lora_cells(base: Base) -> list[Cell]:
    cells = []
    for r in lora.RANKS:
        folder = lora.adapters_folder(base.eval.checkpoint, base.eval.checkpoint_id, r)
        cells.append(
            base.cell(
                f"r {r}",
                {"r": r},
                variant=QE,
                checkpoint=str(folder),
                checkpoint_id=folder_id(folder),
            )
        )
    return cells


def _lora_paper(rows) -> list:
    body = [[r, *v] for r, v in paper.LORA_RANK.items()]
    return _paper_table(["r", "latency ms", "memory GB", "SR %", "SPL"], body, "LoRA ranks.")


SWEEPS.register(
    Study(
        "lora-rank",
        "LoRA rank of EdgeNav-QE's adapters, 16 to 256 (adapters unmerged, priced as "
        "their own low-rank MatMuls).",
        lora.cost_note(),
        _lora_cells,
        _curves("r", "LoRA rank"),
        _lora_paper,
        reference="r 64",
    )
)


# ---- scenes ----------------------------------------------------------------------------------
def _scene_cells(base: Base) -> list[Cell]:
    return [base.cell(f, {"family": f}, variant=QE, family=f) for f in FAMILIES]


def _scenes_paper(rows) -> list:
    body = [[k, *v] for k, v in paper.CROSS_DATASET.items()]
    return _paper_table(
        ["dataset", "latency ms", "SR %"],
        body,
        "cross-dataset generalisation of EdgeNav-QE (trained on MP3D).",
    )


SWEEPS.register(
    Study(
        "scenes",
        "EdgeNav-QE on every scene family's test split (trained on one): cross-scene "
        "generalisation, the paper's cross-dataset table.",
        f"Cost: {len(FAMILIES)} navigation runs per seed (new scenes are generated on first use).",
        _scene_cells,
        _curves("family", "scene families"),
        _scenes_paper,
        reference=None,
    )
)


# ---- ablation --------------------------------------------------------------------------------
ABLATION = {
    "fp16": (False, False),
    "static-qlora": (True, False),
    "only-dee": (False, True),
    QE: (True, True),
}  # variant -> (QLoRA, DEE)


def _ablation_cells(base: Base) -> list[Cell]:
    names = {"static-qlora": "only-qlora"}
    return [
        base.cell(names.get(v, v), {"qlora": q, "dee": d}, variant=v)
        for v, (q, d) in ABLATION.items()
    ]


def _ablation_paper(rows) -> list:
    body = [
        [v, q, d, *paper.TABLE1[v][1:2], paper.TABLE1[v][3], *paper.TABLE1[v][4:6]]
        for v, (q, d) in ABLATION.items()
    ]
    return _paper_table(
        ["variant", "QLoRA", "DEE", "latency ms", "memory GB", "SR %", "SPL"],
        body,
        "the QLoRA x DEE ablation.",
    )


SWEEPS.register(
    Study(
        "ablation",
        "QLoRA x DEE: fp16, only-qlora (static-qlora), only-dee, edgenav-qe.",
        "Cost: four navigation runs per seed.",
        _ablation_cells,
        standard_figures,
        _ablation_paper,
    )
)


# ---- stress ----------------------------------------------------------------------------------
def _stress_settings(base: Base) -> dict[str, dict]:
    out = {f"CPU load {x:.0%}": {"cpu_load": x} for x in CPU_LOADS}
    out["CPU 70% + clock cap 0.8"] = {"cpu_load": 0.7, "clock_cap": 0.8}
    out[f"ambient {HOT_C:g} C, fan"] = {"ambient_c": HOT_C, "cooling": "fan"}
    out[f"ambient {HOT_C:g} C, passive"] = {"ambient_c": HOT_C, "cooling": "passive"}
    out["clock cap 0.6"] = {"clock_cap": 0.6}
    return out


def _stress_cells(base: Base) -> list[Cell]:
    return [
        base.cell(label, {"setting": label}, emus=(replace(base.emu, **change),), variant=QE)
        for label, change in _stress_settings(base).items()
    ]


def _stress_figures(results, rows, folder, base):
    timeline = (
        plots.timelines(results, base.emu.arch, folder / "timelines.png"),
        "GPU clock and junction temperature under stress",
    )
    return [*standard_figures(results, rows, folder, base), timeline]


def _stress_paper(rows) -> list:
    by = {r["params"]["setting"]: r["cost"][r["target"]]["latency_ms"]["mean"] for r in rows}
    nominal, hot = by.get("CPU load 0%"), by.get("CPU 70% + clock cap 0.8")
    kept = nominal / hot if nominal and hot else math.nan
    return [
        (
            "p",
            f"Paper ({paper.SOURCE}): at {paper.STRESS['cpu_load']:.0%} CPU load with "
            f"throttling to 80% of peak, EdgeNav-QE keeps {paper.STRESS['kept_performance']:.0%}"
            f" of nominal performance (latency {paper.STRESS['latency_ms']} ms). Here "
            f"(CPU 70% + clock cap 0.8 against CPU 0%): {kept:.0%} of nominal "
            "(nominal mean latency / stressed mean latency).",
        )
    ]


SWEEPS.register(
    Study(
        "stress",
        "EdgeNav-QE under CPU load 0-90%, a hot enclosure with fan or passive cooling, "
        "and clock caps: how the latency distribution and the clock move.",
        f"Cost: one navigation run per seed, {len(CPU_LOADS) + 4} emulations.",
        _stress_cells,
        _stress_figures,
        _stress_paper,
        reference=None,
    )
)


# ---- profiles --------------------------------------------------------------------------------
def _profile_cells(base: Base) -> list[Cell]:
    from orin_emu.profile import list_profiles, load_profile

    cells = []
    for name in list_profiles():
        for mode in load_profile(name).power_modes:
            emu = replace(base.emu, profile=name, power_mode=mode)
            cells += [
                base.cell(
                    f"{v} @ {name} {mode}", {"device": f"{name} {mode}"}, emus=(emu,), variant=v
                )
                for v in VARIANTS
            ]
    return cells


def _profiles_figures(results, rows, folder, base):
    return [
        (plots.budget_grid(rows, folder / "budgets.png"), "Budgets met per module and mode"),
        (plots.pareto(rows, folder / "pareto.png"), "SR vs mean latency"),
    ]


SWEEPS.register(
    Study(
        "profiles",
        "Every Orin module and power mode x every variant: which meets the budgets where.",
        "Cost: seven navigation runs per seed (once), one emulation per variant, module and mode.",
        _profile_cells,
        _profiles_figures,
        reference=None,
    )
)


def docs_table() -> str:
    """The README's table of sweeps (a test holds the README to it)."""
    lines = ["| sweep | what | cost |", "|---|---|---|"]
    lines += [f"| `{s.name}` | {s.help} | {s.cost} |" for s in SWEEPS]
    return "\n".join(lines)
