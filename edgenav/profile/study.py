"""A study: cells x seeds run in two phases, then assembled per cell.

1. Navigation: every distinct ``EvalUnit`` of every cell (a sweep's cells share units where
   their navigation is the same, e.g. the stress sweep navigates once).
2. Pricing: the exports the cells need (cached, built by the workers; a worker that misses
   one builds it), then one ``EmuUnit`` per cell, architecture and seed with that seed's
   depth trace in episode order.

``CellResult`` holds a cell's episodes (one row per seed and episode), its steps (one row per
step, with the latency and energy of every priced architecture) and each emulation's summary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from edgenav.profile.execute import run_tasks
from edgenav.profile.navigate import run_eval_unit
from edgenav.profile.pricing import export_key, prepare_export, run_emu_unit
from edgenav.profile.spec import Cell, EvalSpec, dataset_size


@dataclass
class CellResult:
    cell: Cell
    episodes: pd.DataFrame
    steps: pd.DataFrame
    emulation: dict[str, dict[int, dict]]  # arch -> seed -> emulator summary

    @property
    def archs(self) -> list[str]:
        return [e.arch for e in self.cell.emus]


def _meta(spec: EvalSpec) -> dict:
    from edgenav.model.trained import TrainedLAM

    return TrainedLAM.open(spec.checkpoint).meta


def _navigation(spec: EvalSpec, seeds, store) -> tuple[pd.DataFrame, pd.DataFrame]:
    parts = [store.load(u.key) for u in spec.units(seeds)]
    episodes = pd.concat([p["episodes"] for p in parts], ignore_index=True)
    steps = pd.concat([p["steps"] for p in parts], ignore_index=True)
    return episodes, steps


def prepare_benchmarks(cells: list[Cell], seeds) -> None:
    """Generate the episode sets once, here, before workers would each generate them."""
    from edgenav.env.benchmark import load_benchmark

    wanted = {(c.eval.split, c.eval.family, dataset_size(c.eval.split, c.eval.episodes))
              for c in cells}  # fmt: skip
    for split, family, size in sorted(wanted, key=str):
        for seed in seeds:
            load_benchmark(split, family, seed, size)


def run_study(cells: list[Cell], seeds, store, executor) -> list[CellResult]:
    prepare_benchmarks(cells, seeds)
    tasks = [(u.key, run_eval_unit, (u,)) for c in cells for u in c.eval.units(seeds)]
    run_tasks(executor, tasks, store, "navigating")
    navigation = {c.eval: _navigation(c.eval, seeds, store) for c in cells}
    exports = [(export_key(e, c.eval), prepare_export, (e, c.eval)) for c in cells for e in c.emus]
    run_tasks(executor, exports, store, "exporting")
    tasks = []
    for c in cells:
        steps, meta = navigation[c.eval][1], _meta(c.eval)
        for u in c.emu_units(seeds):
            layers = steps.loc[steps.seed == u.seed, "exit_layer"].to_numpy(np.int64)
            tasks.append((u.key, run_emu_unit, (u, layers, meta)))
    run_tasks(executor, tasks, store, "emulating")
    return [_assemble(c, *navigation[c.eval], seeds, store) for c in cells]


def _assemble(cell: Cell, episodes, steps, seeds, store) -> CellResult:
    steps, emulation = steps.copy(), {}
    for emu in cell.emus:
        per_seed = {}
        for u in (u for u in cell.emu_units(seeds) if u.emu == emu):
            res = store.load(u.key)
            rows = (steps.seed == u.seed).to_numpy()
            for col in ("latency_ms", "energy_mj", "gflops"):
                steps.loc[rows, f"{col}:{emu.arch}"] = res["steps"][col].to_numpy()
            per_seed[u.seed] = res["summary"]
        emulation[emu.arch] = per_seed
    target = cell.emus[0].arch
    per_ep = steps.groupby(["seed", "index"])[f"latency_ms:{target}"].mean()
    episodes = episodes.merge(per_ep.rename("latency_ms").reset_index(), on=["seed", "index"])
    return CellResult(cell, episodes, steps, emulation)
