"""Emulated latency of the real-graph suite at its standard sizes (batch 1) on AGX Orin 64GB MAXN.

For each model of ``tests/orin_emu/real_graphs.py`` (built here with random weights, exported at
its published configuration and usual input), one forward (``--workload single-pass``) is
emulated exactly as ``edgenav emulate --onnx`` does it (``edgenav.commands.emulate.run``):
TensorRT at FP16 and INT8 (``--precision w8a8``), and MLC / torch-eager at FP16. The median step
latency is printed beside a published figure where one is known: those are validation only,
never fitted (the emulator is fitted to orin_emu/data/orin-calibration.json alone), and the
configuration they were measured in is named with their source.

Run: ``.venv/bin/python benchmarks/bench_real_graphs.py [--models resnet-50,vit-b-16]
[--size small] [--graphs DIR]`` (exports take minutes at the standard sizes; ``--graphs`` keeps
them for the next run).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "orin_emu"))  # real_graphs: the suite's one model list

PROFILE, MODE = "jetson-agx-orin-64gb", "MAXN"
COLUMNS = (("tensorrt", "fp16"), ("tensorrt", "w8a8"), ("mlc", "fp16"), ("torch-eager", "fp16"))
# model -> (ms, what was measured, source): published, NOT fitted
PUBLISHED = {
    "resnet-50": (
        0.64,
        "INT8 TensorRT, SingleStream p90 latency, 224x224",
        "MLPerf Inference v3.0 Edge, closed, NVIDIA Jetson AGX Orin 64GB MaxN (from memory)",
    ),
}


def emulate_ms(path: Path, runtime: str, precision: str) -> float:
    """Median latency of one forward, as `edgenav emulate --onnx PATH --workload single-pass`."""
    from edgenav.commands.emulate import add_arguments, run

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(
        ["--onnx", str(path), "--profile", PROFILE, "--power-mode", MODE, "--runtime", runtime,
         "--precision", precision, "--workload", "single-pass", "--steps", "20", "--no-thermal"]
    )  # fmt: skip
    return run(args).summary()["latency_ms"]["p50"]


def main() -> None:
    from real_graphs import REAL_GRAPHS, SIZES, export

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", default=None, help="comma-separated names (default: all)")
    p.add_argument("--size", choices=SIZES, default="standard")
    p.add_argument("--graphs", default=None, help="folder to keep exported graphs in")
    a = p.parse_args()
    wanted = set(a.models.split(",")) if a.models else {g.name for g in REAL_GRAPHS}
    folder = Path(a.graphs or tempfile.mkdtemp(prefix="real-graphs-"))
    folder.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("ORIN_EMU_CACHE", str(folder / "orin_emu-cache"))
    head = "  ".join(f"{rt} {'int8' if pr == 'w8a8' else pr:>4}" for rt, pr in COLUMNS)
    print(f"emulated ms per forward, {PROFILE} {MODE}, batch 1 ({a.size} size)")
    print(f"{'model':<22} {'input':<24} {head}  published, not fitted")
    for graph in REAL_GRAPHS:
        if graph.name not in wanted:
            continue
        path = folder / f"{graph.name}-{a.size}.onnx"
        t0 = time.perf_counter()
        if not path.is_file():
            export(graph, a.size, path)
        cells = []
        for rt, pr in COLUMNS:
            width = len(f"{rt} {pr:>4}")
            cells.append(f"{emulate_ms(path, rt, pr):>{width}.3f}")
        pub = PUBLISHED.get(graph.name) if a.size == "standard" else None
        note = f"{pub[0]:.2f} ms ({pub[1]}; {pub[2]})" if pub else "-"
        shown = graph.input if a.size == "standard" else "small"
        print(f"{graph.name:<22} {shown:<24} {'  '.join(cells)}  {note}", flush=True)
        print(f"{'':<22} (export + emulate {time.perf_counter() - t0:.0f} s)", file=sys.stderr)


if __name__ == "__main__":
    main()
