"""Time building the weightless OpenVLA-7B segment graphs from scratch, and tracing them.

Target (issue 2): under 60 s in total on one core: export (torch -> ONNX on the meta device)
plus orin_emu tracing and lowering of every distinct graph, with an empty trace cache.
Run: .venv/bin/python benchmarks/bench_export.py   (BENCH_ARCH=llama-3-8b for another arch)
"""

import os
import tempfile
import time
from pathlib import Path

import torch

ARCH = os.environ.get("BENCH_ARCH", "openvla-7b")


def main() -> None:
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["ORIN_EMU_CACHE"] = str(Path(tmp) / "cache")  # from scratch: no cached traces
        from edgenav.export import export_segments
        from orin_emu.formats import get_format
        from orin_emu.runtime import get_runtime
        from orin_emu.segments import SegmentedModel

        t0 = time.perf_counter()
        manifest = export_segments(ARCH, Path(tmp) / "graphs")
        t1 = time.perf_counter()
        model = SegmentedModel.load(manifest)
        firsts = {s.onnx: s.name for s in reversed(model.manifest.segments)}
        trt, nf4 = get_runtime("tensorrt"), get_format("nf4")
        for name in firsts.values():
            model.kernels(name, seq=280, past=0, runtime=trt, precision=nf4)
        t2 = time.perf_counter()
        export_segments(ARCH, Path(tmp) / "graphs")
        t3 = time.perf_counter()
        sizes = {f: (manifest.parent / f).stat().st_size // 1024 for f in firsts}
        fp16 = sum(model.weight_bytes(get_format("fp16")).values())
    print(
        f"{ARCH}: export {t1 - t0:.1f} s, trace+lower {t2 - t1:.1f} s, total {t2 - t0:.1f} s "
        f"(target < 60 s, 1 thread); cached re-export {1e3 * (t3 - t2):.1f} ms"
    )
    print(
        f"graph sizes (KiB): {sizes}; fp16 weight bytes of one instance each: {fp16 / 1e9:.2f} GB"
    )


if __name__ == "__main__":
    main()
