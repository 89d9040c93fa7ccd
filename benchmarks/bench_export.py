"""Time building the weightless OpenVLA-7B segment graphs from scratch, and tracing them.

Target (issue 2): under 60 s in total on one core, export (torch -> ONNX on the meta device)
plus orin_emu tracing of every distinct graph. Run: .venv/bin/python benchmarks/bench_export.py
"""

import json
import os
import tempfile
import time

import torch

from edgenav.export import export_segments
from orin_emu.onnx_trace import trace_onnx

ARCH = os.environ.get("BENCH_ARCH", "openvla-7b")


def main() -> None:
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        manifest = export_segments(ARCH, out)
        t1 = time.perf_counter()
        files = sorted({s["onnx"] for s in json.loads(manifest.read_text())["segments"]})
        for f in files:
            trace_onnx(os.path.join(out, f), {"seq": 280, "past": 0})
        t2 = time.perf_counter()
        export_segments(ARCH, out)
        t3 = time.perf_counter()
        sizes = {f: os.path.getsize(os.path.join(out, f)) // 1024 for f in files}
    print(
        f"{ARCH}: export {t1 - t0:.1f} s, trace {t2 - t1:.1f} s, total {t2 - t0:.1f} s "
        f"(target < 60 s, 1 thread); cached re-export {1e3 * (t3 - t2):.1f} ms"
    )
    print("graph sizes (KiB):", sizes)


if __name__ == "__main__":
    main()
