"""Table 1 from a study's cells: navigation and emulated cost per row, with intervals and n.

Intervals (95%) pool the episodes of every seed (each seed is its own set of unseen scenes):
success rate by Wilson's score interval, SPL / SoftSPL / exit ratio by a seeded percentile
bootstrap over episodes, and latency by the same bootstrap over episodes of each episode's mean
step latency, weighted by its steps (steps within an episode are correlated; episodes are the
independent units). p50/p95/p99 are over all steps. Peak memory, achieved TFLOPS (TOPS for
INT8 math) and energy per step are the emulator's over all seeds' steps.

Budgets: a row meets the memory budget when its peak memory is <= ``memory_gb`` and the latency
budget when its *mean* step latency is <= ``latency_ms`` (the paper's Table 1 reports means).

Paired tests compare rows on the same episodes: the exact McNemar test for success, the
Wilcoxon signed-rank test for SPL and for per-episode mean latency.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgenav.model.variant_table import get_variant
from edgenav.profile.study import CellResult
from edgenav.stats import bootstrap, mcnemar, wilcoxon, wilson

EXIT_NAMES = {"none": "", "dee": " + DEE", "static": " + static exit"}
BOOT_SEED = 0  # bootstrap resampling seed (fixed: the same data gives the same interval)


@dataclass(frozen=True)
class Budget:
    memory_gb: float = 8.0  # the paper's edge budgets
    latency_ms: float = 100.0


def precision_label(variant: str) -> str:
    """The paper's precision column: stored format, LoRA, exit rule."""
    v = get_variant(variant)
    lora = " + LoRA" if v.adapters == "lora" else ""
    return f"{v.precision.upper()}{lora}{EXIT_NAMES[v.exits]}"


def _est(e) -> dict:
    return {"mean": e.mean, "ci95": [e.low, e.high], "n": e.n}


def latency(res: CellResult, arch: str) -> dict:
    ms = res.steps[f"latency_ms:{arch}"].to_numpy()
    per_ep = res.steps.groupby(["seed", "index"])[f"latency_ms:{arch}"].agg(["mean", "size"])
    est = bootstrap(per_ep["mean"].to_numpy(), BOOT_SEED, weights=per_ep["size"].to_numpy())
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return {
        "mean": float(ms.mean()),
        "ci95": [est.low, est.high],
        "p50": float(p50),
        "p95": float(p95),
        "p99": float(p99),
        "n_steps": len(ms),
        "n_episodes": est.n,
    }


def priced(res: CellResult, arch: str) -> dict:
    """Emulated cost on ``arch`` over every seed's steps."""
    s = res.steps
    seconds = s[f"latency_ms:{arch}"].sum() / 1e3
    runs = list(res.emulation[arch].values())
    return {
        "latency_ms": latency(res, arch),
        "peak_memory_gb": max(r["peak_memory_gb"] for r in runs),
        "achieved_tflops": float(s[f"gflops:{arch}"].sum() / 1e3 / seconds),
        "energy_mj_per_step": float(s[f"energy_mj:{arch}"].mean()),
        "floor": runs[0]["floor"],
        "power_mode": runs[0]["power_mode"],
    }


def navigation(res: CellResult) -> dict:
    ep = res.episodes
    weights = ep["steps"].to_numpy(np.float64)
    est = {
        "success_rate": wilson(ep["success"]),
        "spl": bootstrap(ep["spl"], BOOT_SEED),
        "soft_spl": bootstrap(ep["soft_spl"], BOOT_SEED + 1),
        "exit_ratio": bootstrap(ep["exit_ratio"], BOOT_SEED + 2, weights=weights),
        "mean_exit_layer": bootstrap(ep["mean_exit_layer"], BOOT_SEED + 3, weights=weights),
    }
    out = {k: _est(v) for k, v in est.items()}
    out["per_seed"] = {
        int(seed): {
            "episodes": len(g),
            "success_rate": float(g.success.mean()),
            "spl": float(g.spl.mean()),
        }
        for seed, g in ep.groupby("seed")
    }
    return out


def row(res: CellResult, budget: Budget) -> dict:
    """One table row: the cell's navigation and its pricing on every architecture."""
    target = res.archs[0]
    cost = {arch: priced(res, arch) for arch in res.archs}
    main = cost[target]
    meets = {
        "memory": main["peak_memory_gb"] <= budget.memory_gb,
        "latency": main["latency_ms"]["mean"] <= budget.latency_ms,
    }
    return {
        "name": res.cell.label,
        "variant": res.cell.eval.variant,
        "precision": precision_label(res.cell.eval.variant),
        "params": res.cell.params,
        "navigation": navigation(res),
        "cost": cost,
        "target": target,
        "device": f"{res.cell.emus[0].profile} {main['power_mode']}",
        "meets": meets,
        "episodes": len(res.episodes),
        "steps": len(res.steps),
    }


def json_row(r: dict) -> dict:
    """The ``--json`` contract's entry for a row."""
    main, nav = r["cost"][r["target"]], r["navigation"]
    lat = main["latency_ms"]
    return {
        "name": r["name"],
        "precision": r["precision"],
        "latency_ms": {k: lat[k] for k in ("mean", "ci95", "p50", "p95", "p99")},
        "peak_memory_gb": main["peak_memory_gb"],
        "success_rate": nav["success_rate"]["mean"],
        "spl": nav["spl"]["mean"],
        "soft_spl": nav["soft_spl"]["mean"],
        "achieved_tflops": main["achieved_tflops"],
        "exit_ratio": nav["exit_ratio"]["mean"],
        "energy_mj_per_step": main["energy_mj_per_step"],
        "meets_budget": all(r["meets"].values()),
    }


def paired_tests(results: list[CellResult], reference: str) -> list[dict]:
    """Each row against ``reference`` (a row label) on the episodes both played."""
    by_label = {r.cell.label: r for r in results}
    if reference not in by_label:
        return []
    ref = by_label[reference]
    out = []
    for res in results:
        if res is ref:
            continue
        both = ref.episodes.merge(res.episodes, on=["seed", "index"], suffixes=("_a", "_b"))
        tests = {
            "success": mcnemar(both.success_a, both.success_b),
            "spl": wilcoxon(both.spl_a, both.spl_b),
            "latency_ms": wilcoxon(both.latency_ms_a, both.latency_ms_b),
        }
        out.append({"a": reference, "b": res.cell.label, "episodes": len(both), **tests})
    return out


def episode_table(results: list[CellResult]):
    import pandas as pd

    return pd.concat(
        [r.episodes.assign(cell=r.cell.label, variant=r.cell.eval.variant) for r in results],
        ignore_index=True,
    )


def step_table(results: list[CellResult]):
    import pandas as pd

    return pd.concat(
        [r.steps.assign(cell=r.cell.label, variant=r.cell.eval.variant) for r in results],
        ignore_index=True,
    )


def summary_frame(rows: list[dict]):
    """The summary table (CSV): one flat row per cell."""
    import pandas as pd

    flat = []
    for r in rows:
        nav = r["navigation"]
        item = {
            "name": r["name"],
            "variant": r["variant"],
            "precision": r["precision"],
            **{k: v for k, v in r["params"].items()},
            "episodes": r["episodes"],
            "steps": r["steps"],
        }
        for key in ("success_rate", "spl", "soft_spl", "exit_ratio", "mean_exit_layer"):
            item[key], (item[f"{key}_lo"], item[f"{key}_hi"]) = nav[key]["mean"], nav[key]["ci95"]
        for arch, c in r["cost"].items():
            lat = c["latency_ms"]
            item |= {f"{arch}:latency_ms_{k}": lat[k] for k in ("mean", "p50", "p95", "p99")}
            item[f"{arch}:latency_ms_lo"], item[f"{arch}:latency_ms_hi"] = lat["ci95"]
            item |= {
                f"{arch}:{k}": c[k]
                for k in ("peak_memory_gb", "achieved_tflops", "energy_mj_per_step")
            }
            item[f"{arch}:floor_ms_full"] = c["floor"]["floor_ms_full"]
        item |= {f"meets_{k}": v for k, v in r["meets"].items()}
        flat.append(item)
    return pd.DataFrame(flat)
