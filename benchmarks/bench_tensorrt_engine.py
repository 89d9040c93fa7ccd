"""TensorRT engines of a ResNet-50: emulated batch-1 latency, FP16 and INT8, beside published.

Builds a ResNet-50 (torchvision's layout, defined here in torch so torchvision is not needed)
with random weights, exports it to ONNX (FP32, BatchNormalization kept as nodes, as the dynamo
exporter writes it), and an explicitly quantized copy (onnxruntime ``quantize_static``, QDQ
format, per-channel weights, 4 random calibration images). Prices one forward (``single-pass``,
batch 1, 224x224) on jetson-agx-orin-64gb MAXN with the ``tensorrt`` runtime:

- FP16: the FP32 graph at ``--precision fp16``;
- INT8 implicit: the FP32 graph at ``--precision w8a8`` (TensorRT calibrating it itself);
- INT8 explicit: the QDQ graph as stored.

Nothing here is fitted: the published figure is printed beside the emulated one only.
Run: ``.venv/bin/python benchmarks/bench_tensorrt_engine.py``.
"""

from __future__ import annotations

import sys
import tempfile
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

PROFILE, MODE = "jetson-agx-orin-64gb", "MAXN"
# Published, not fitted (validation only): MLPerf Inference Edge, closed division, ResNet-50
# SingleStream 90th-percentile latency on Jetson AGX Orin (TensorRT, INT8, GPU), from memory of
# the v2.1-v3.1 results tables (mlcommons.org): about 0.6-0.9 ms. Verify before quoting.
PUBLISHED_INT8_MS = "~0.6-0.9 (MLPerf Inference Edge SingleStream, INT8; from memory, verify)"


class Bottleneck(nn.Module):
    """torchvision's ResNet-50 bottleneck: 1x1 -> 3x3 (stride) -> 1x1 x4, residual add."""

    def __init__(self, cin: int, width: int, stride: int):
        super().__init__()
        cout = 4 * width
        self.body = nn.Sequential(
            nn.Conv2d(cin, width, 1, bias=False), nn.BatchNorm2d(width), nn.ReLU(),
            nn.Conv2d(width, width, 3, stride, 1, bias=False), nn.BatchNorm2d(width), nn.ReLU(),
            nn.Conv2d(width, cout, 1, bias=False), nn.BatchNorm2d(cout),
        )  # fmt: skip
        self.down = (
            nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
            if stride != 1 or cin != cout
            else nn.Identity()
        )

    def forward(self, x):
        return torch.relu(self.body(x) + self.down(x))


def resnet50() -> nn.Module:
    layers, cin = [], 64
    for width, blocks, stride in ((64, 3, 1), (128, 4, 2), (256, 6, 2), (512, 3, 2)):
        for i in range(blocks):
            layers.append(Bottleneck(cin, width, stride if i == 0 else 1))
            cin = 4 * width
    return nn.Sequential(
        nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64), nn.ReLU(),
        nn.MaxPool2d(3, 2, 1), *layers, nn.AdaptiveAvgPool2d(1), nn.Flatten(),
        nn.Linear(2048, 1000),
    ).eval()  # fmt: skip


def export(folder: Path) -> tuple[Path, Path]:
    """(FP32 graph, QDQ INT8 graph) of a random-weight ResNet-50."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, quantize_static

    torch.manual_seed(0)
    fp32 = folder / "resnet50.onnx"
    x = torch.randn(1, 3, 224, 224)
    torch.onnx.export(resnet50(), (x,), str(fp32), input_names=["image"], dynamo=True,
                      optimize=False, verbose=False)  # fmt: skip

    class Images(CalibrationDataReader):
        def __init__(self):
            rng = np.random.default_rng(0)
            self.batches = iter(
                [{"image": rng.standard_normal((1, 3, 224, 224), np.float32)} for _ in range(4)]
            )

        def get_next(self):
            return next(self.batches, None)

    folded = folder / "resnet50.folded.onnx"  # the TorchScript exporter folds BN into convs,
    torch.onnx.export(resnet50(), (x,), str(folded), input_names=["image"], dynamo=False)
    qdq = folder / "resnet50.qdq.onnx"  # as ORT's quantization pre-processing expects
    quantize_static(str(folded), str(qdq), Images(), quant_format=QuantFormat.QDQ,
                    per_channel=True)  # fmt: skip
    return fp32, qdq


def emulate_ms(path: Path, precision: str | None, graph: bool = True) -> tuple[float, int]:
    """(p50 latency in ms, kernels launched) of one batch-1 forward on the TensorRT runtime
    (``graph=False``: the same engine enqueued kernel by kernel, without CUDA-graph replay)."""
    from orin_emu.profile import load_profile
    from orin_emu.runtime import get_runtime
    from orin_emu.segments import SegmentedModel
    from orin_emu.sim import SimConfig, run_workload
    from orin_emu.workload import WorkloadOptions

    model = SegmentedModel.from_onnx(path)
    runtime = replace(get_runtime("tensorrt"), graph_replay=graph)
    cfg = SimConfig(profile=load_profile(PROFILE), power_mode=MODE, runtime=runtime,
                    precision=precision, jitter=0.0, thermal=False)  # fmt: skip
    result = run_workload(model, "single-pass", WorkloadOptions(steps=1), cfg)
    kernels = len(model.kernels("single", seq=1, runtime=cfg.runtime, precision=cfg.precision))
    return float(result.summary()["latency_ms"]["p50"]), kernels


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        fp32, qdq = export(Path(tmp))
        rows = [
            ("FP16", fp32, "fp16"),
            ("INT8 implicit (--precision w8a8)", fp32, "w8a8"),
            ("INT8 explicit (QDQ graph)", qdq, None),
        ]
        print(f"ResNet-50, batch 1, 224x224, {PROFILE} {MODE}, runtime tensorrt")
        print(f"{'engine':36s} {'kernels':>8s} {'emulated ms':>12s} {'no CUDA graph':>14s}")
        for label, path, precision in rows:
            ms, n = emulate_ms(path, precision)
            stream, _ = emulate_ms(path, precision, graph=False)
            print(f"{label:36s} {n:8d} {ms:12.3f} {stream:14.3f}")
        print(f"published, not fitted: INT8 {PUBLISHED_INT8_MS}")


if __name__ == "__main__":
    main()
