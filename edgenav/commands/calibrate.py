"""``edgenav calibrate``: every calibration point of orin-calibration.json, measured vs predicted.

The hardware model's microbenchmark and power points and the emulator's end-to-end decode
points (``orin_emu.runtime_fit``) share one registry. ``--fit-runtime`` refits the runtime
parameters (runtime_fit.json); ``--refresh-graphs`` re-exports the end-to-end models' weightless
graphs that orin_emu ships for those points (after an exporter change).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path


def refresh_graphs() -> list[Path]:
    """Re-export the decode-point architectures into orin_emu's data folder."""
    from edgenav.export import export_segments
    from orin_emu.runtime_fit import GRAPH_ARCHS, GRAPHS_DIR

    written = []
    GRAPHS_DIR.mkdir(parents=True, exist_ok=True)
    for arch in GRAPH_ARCHS:
        with tempfile.TemporaryDirectory(dir=GRAPHS_DIR) as tmp:
            manifest = export_segments(arch, Path(tmp) / "export", weightless=True)
            staged = Path(tmp) / "staged"
            staged.mkdir()
            for f in [manifest, *manifest.parent.glob("*.onnx")]:
                shutil.copy2(f, staged / f.name)
            final = GRAPHS_DIR / arch
            old = Path(tmp) / "old"
            if final.exists():
                final.rename(old)
            staged.rename(final)  # the old folder goes away with the temp dir
        written.append(final)
    return written


def _fmt(value) -> str:
    if isinstance(value, tuple | list):
        return f"{value[0]:.4g}-{value[1]:.4g}"
    return f"{value:.4g}"


def _main(args: argparse.Namespace) -> int:
    if args.refresh_graphs:
        for path in refresh_graphs():
            print(f"exported {path}")
    from orin_emu import runtime_fit
    from orin_emu.calibration import calibration_report

    if args.fit_runtime:
        fit = runtime_fit.write_runtime_fit()
        print(f"wrote {runtime_fit.FIT_PATH}: {json.dumps(fit['runtimes'])}")
        from orin_emu.runtime import _fitted

        _fitted.cache_clear()
    rows = calibration_report()
    if args.json:
        print(json.dumps(rows))
        return 0
    width = max(len(r["id"]) for r in rows)
    print(f"{'id':<{width}}  {'measured':>12}  {'predicted':>10}  {'error %':>8}  unit")
    for r in rows:
        print(
            f"{r['id']:<{width}}  {_fmt(r['measured']):>12}  {r['predicted']:>10.4g}  "
            f"{r['error_pct']:>+8.2f}  {r['unit']}"
        )
    worst = max(abs(r["error_pct"]) for r in rows)
    print(f"{len(rows)} points, worst |error| {worst:.2f}%")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="calibration points: measured vs predicted",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--fit-runtime", action="store_true", help="refit runtime_fit.json first")
    p.add_argument(
        "--refresh-graphs",
        action="store_true",
        help="re-export the decode models' weightless graphs first",
    )
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=_main)
