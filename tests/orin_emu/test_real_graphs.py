"""Real graphs (``real_graphs.REAL_GRAPHS``: ResNet-18/50, MobileNetV2/V3, EfficientNet-B0,
ViT-B/16, DETR, RetinaNet, BERT, a Whisper encoder, GPT-2) at their small sizes: each is traced
with no op left to the fallback, lowered for every runtime into kinds the fusion pass knows, and
priced; RetinaNet's NMS post-processing also runs in onnxruntime."""

from __future__ import annotations

import pytest
from real_graphs import REAL_GRAPHS, RETINA_SMALL_TOP_K, export

from orin_emu.formats import get_format
from orin_emu.hardware import KernelTable
from orin_emu.lowering import KINDS, lower, reprice_weights
from orin_emu.onnx_trace import trace_onnx
from orin_emu.profile import load_profile
from orin_emu.runtime import RUNTIMES


@pytest.fixture(scope="session")
def real_graph(tmp_path_factory):
    """Exports on first use, once per session (an export takes seconds; tracing is cheap)."""
    folder = tmp_path_factory.mktemp("real-graphs")
    paths = {}

    def get(name: str):
        if name not in paths:
            graph = next(g for g in REAL_GRAPHS if g.name == name)
            paths[name] = export(graph, "small", folder / f"{name}.onnx")
        return paths[name]

    return get


@pytest.mark.parametrize("name", [g.name for g in REAL_GRAPHS])
def test_real_graph_traces_lowers_and_prices_on_every_runtime(real_graph, name):
    trace = trace_onnx(real_graph(name))
    assert not [n.op_type for n in trace if n.kind == "fallback"]  # every op has a cost function
    assert {n.kind for n in trace} <= KINDS
    assert sum(n.flops for n in trace) > 0
    prof = load_profile("jetson-agx-orin-64gb")
    mode = prof.mode("MAXN")
    for fmt in ("fp16", "w8a8"):
        nodes = reprice_weights(trace, get_format(fmt))
        for runtime in RUNTIMES:
            kernels = lower(nodes, runtime)
            times = KernelTable(kernels).times_s(prof, mode, mode.gpu_max_mhz)
            launched = [k.kind != "view" for k in kernels]
            assert all(t > 0 for t, run in zip(times, launched, strict=True) if run)
            # lowering keeps every FLOP (fusion changes launches and DRAM bytes, not math)
            assert sum(k.flops for k in kernels) == pytest.approx(sum(n.flops for n in nodes))


def test_retinanet_post_processing_runs_in_onnxruntime_as_in_torch(real_graph):
    """The detector's tail is real ONNX (TopK per level, box decoding, NonMaxSuppression and
    the Gathers of what it selects): onnxruntime runs the exported graph and keeps the same
    detections as the torch module's own greedy NMS, fewer than the candidates (it suppresses)."""
    import numpy as np
    import onnx
    import onnxruntime as ort
    import torch

    name = "retinanet"
    path = real_graph(name)
    onnx.checker.check_model(str(path), full_check=True)
    assert "NonMaxSuppression" in {n.op_type for n in onnx.load(str(path)).graph.node}
    torch.manual_seed(0)  # as export() builds it: the same weights
    module, (image,) = next(g for g in REAL_GRAPHS if g.name == name).build("small")
    with torch.no_grad():
        expected = [t.numpy() for t in module.eval()(image)]
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    boxes, scores, labels = session.run(None, {session.get_inputs()[0].name: image.numpy()})
    assert 0 < len(scores) < 5 * RETINA_SMALL_TOP_K
    np.testing.assert_array_equal(labels, expected[2])
    np.testing.assert_allclose(scores, expected[1], rtol=1e-5)
    np.testing.assert_allclose(boxes, expected[0], rtol=1e-4, atol=1e-3)
