"""Figures of a study (matplotlib, Agg): each function draws one and writes it as a PNG.

- ``latency_cdf``: step latency CDF per row (steps leaving at different exits make steps).
- ``pareto``: SR vs mean latency, with the Pareto front (no row both faster and better).
- ``exit_histogram``: where the steps of each row with exits leave.
- ``curves``: a sweep's metrics against its parameter (tau curves, LoRA rank, ...).
- ``timelines``: GPU clock and junction temperature over the emulated run (stress).
- ``budget_grid``: which row meets the budgets on which module and power mode.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from orin_emu.atomic import atomic_path

DPI = 110


def _figure(rows: int = 1, cols: int = 1, size=(7.0, 4.2)):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(rows, cols, figsize=size, squeeze=False)


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=DPI)
    plt.close(fig)
    return path


def latency_cdf(results, arch: str, path: Path) -> Path:
    fig, ax = _figure()
    for res in results:
        ms = np.sort(res.steps[f"latency_ms:{arch}"].to_numpy())
        ax[0, 0].step(ms, np.arange(1, len(ms) + 1) / len(ms), where="post", label=res.cell.label)
    ax[0, 0].set(
        xlabel=f"step latency on {arch} (ms)",
        ylabel="fraction of steps",
        title="Latency CDF per row (steps leave at different exits)",
    )
    ax[0, 0].legend(fontsize=7)
    ax[0, 0].grid(alpha=0.3)
    return _save(fig, path)


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of (latency, SR) points no other point beats on both (lower, higher)."""
    return [
        i
        for i, (lat, sr) in enumerate(points)
        if not any(l2 <= lat and s2 >= sr and (l2, s2) != (lat, sr) for l2, s2 in points)
    ]


def pareto(rows: list[dict], path: Path) -> Path:
    fig, ax = _figure()
    pts = [
        (r["cost"][r["target"]]["latency_ms"]["mean"], r["navigation"]["success_rate"]["mean"])
        for r in rows
    ]
    for r, (lat, sr) in zip(rows, pts, strict=True):
        lo, hi = r["navigation"]["success_rate"]["ci95"]
        ax[0, 0].errorbar(
            lat, sr, yerr=[[max(0.0, sr - lo)], [max(0.0, hi - sr)]], fmt="o", capsize=3
        )
        ax[0, 0].annotate(
            r["name"], (lat, sr), fontsize=7, xytext=(4, 4), textcoords="offset points"
        )
    front = sorted(pts[i] for i in pareto_front(pts))
    ax[0, 0].plot(*zip(*front, strict=True), "k--", lw=1, label="Pareto front")
    ax[0, 0].set(
        xlabel="mean step latency (ms)", ylabel="success rate (95% CI)", title="Success vs latency"
    )
    ax[0, 0].legend(fontsize=7)
    ax[0, 0].grid(alpha=0.3)
    return _save(fig, path)


def exit_histogram(results, path: Path) -> Path:
    shown = [r for r in results if r.steps["exit_layer"].nunique() > 1] or results[:1]
    fig, ax = _figure(1, len(shown), size=(3.2 * len(shown), 3.2))
    for a, res in zip(ax[0], shown, strict=True):
        layers = res.steps["exit_layer"].to_numpy()
        values, counts = np.unique(layers, return_counts=True)
        a.bar([str(v) for v in values], counts / counts.sum())
        a.set(title=res.cell.label, xlabel="exit layer (nano)", ylabel="fraction of steps")
    return _save(fig, path)


def curves(rows: list[dict], param: str, path: Path, title: str) -> Path:
    """Exit ratio and SR (left) and mean latency (right) against the sweep's parameter."""
    fig, ax = _figure(1, 2, size=(10.0, 3.8))
    xs = [str(r["params"][param]) for r in rows]
    for key in ("success_rate", "spl", "exit_ratio"):
        nav = [r["navigation"][key] for r in rows]
        ax[0, 0].errorbar(
            xs,
            [n["mean"] for n in nav],
            capsize=3,
            marker="o",
            label=key,
            yerr=np.abs(np.array([n["ci95"] for n in nav]).T - [n["mean"] for n in nav]),
        )
    ax[0, 0].set(xlabel=param, title=title)
    ax[0, 0].legend(fontsize=7)
    for arch in rows[0]["cost"]:
        lat = [r["cost"][arch]["latency_ms"] for r in rows]
        ax[0, 1].errorbar(
            xs,
            [x["mean"] for x in lat],
            marker="o",
            capsize=3,
            label=arch,
            yerr=np.abs(np.array([x["ci95"] for x in lat]).T - [x["mean"] for x in lat]),
        )
    ax[0, 1].set(xlabel=param, ylabel="mean step latency (ms)", yscale="log")
    ax[0, 1].legend(fontsize=7)
    for a in ax[0]:
        a.grid(alpha=0.3)
        a.tick_params(axis="x", labelrotation=30, labelsize=7)
    return _save(fig, path)


def timelines(results, arch: str, path: Path) -> Path:
    fig, ax = _figure(2, 1, size=(8.0, 5.0))
    for res in results:
        seed = min(res.emulation[arch])
        tl = res.emulation[arch][seed]["timeline"]
        t = np.asarray(tl["t_s"], float)
        ax[0, 0].plot(t, np.asarray(tl["clock_mhz"], float), label=res.cell.label)
        ax[1, 0].plot(t, np.asarray([np.nan if v is None else v for v in tl["temp_c"]], float))
    ax[0, 0].set(ylabel="GPU clock (MHz)", title=f"Clock and temperature on {arch} (seed {seed})")
    ax[1, 0].set(xlabel="emulated time (s)", ylabel="junction temperature (C)")
    ax[0, 0].legend(fontsize=6, ncol=2)
    return _save(fig, path)


def budget_grid(rows: list[dict], path: Path) -> Path:
    """Rows are (device, variant) cells; green where both budgets are met."""
    devices = list(dict.fromkeys(r["params"]["device"] for r in rows))
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    grid = np.full((len(devices), len(variants)), np.nan)
    for r in rows:
        grid[devices.index(r["params"]["device"]), variants.index(r["variant"])] = sum(
            r["meets"].values()
        ) / len(r["meets"])
    fig, ax = _figure(size=(1.1 * len(variants) + 3, 0.35 * len(devices) + 1.5))
    ax[0, 0].imshow(grid, cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
    ax[0, 0].set_xticks(range(len(variants)), variants, rotation=30, fontsize=7)
    ax[0, 0].set_yticks(range(len(devices)), devices, fontsize=7)
    ax[0, 0].set_title("budgets met (green: memory and latency, yellow: one, red: none)")
    return _save(fig, path)
