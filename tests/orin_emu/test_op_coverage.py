"""Op coverage: the new cost functions against hand-computed FLOPs, every kind lowered by every
runtime, and the memory-bound fallback counted by `edgenav emulate` (refused by --strict-ops)."""

from __future__ import annotations

import json
import math

import pytest
from onnx import TensorProto, helper, save
from test_graphs import F16, F32, U8, model, weight

from edgenav.cli import main
from orin_emu import ops
from orin_emu.hardware import KernelTable
from orin_emu.lowering import KINDS, lower
from orin_emu.onnx_trace import trace_onnx
from orin_emu.profile import load_profile
from orin_emu.runtime import RUNTIMES

EMULATE = ["emulate", "--profile", "jetson-agx-orin-64gb", "--workload", "single-pass",
           "--steps", "2", "--no-thermal"]  # fmt: skip


def one(node, inputs, outputs, inits=(), **kw):
    """The traced OpNode of a one-node graph."""
    (traced,) = trace_onnx(model([node], inputs, outputs, inits, **kw))
    return traced


def test_maxpool_prices_as_a_pool_kernel():
    """Problem 1's example: MaxPool was refused ("cannot price op MaxPool")."""
    pool = helper.make_node(
        "MaxPool", ["x"], ["y"], kernel_shape=[3, 3], strides=[2, 2], pads=[1] * 4
    )
    n = one(
        pool,
        [("x", F16, [1, 8, 16, 16])],
        [("y", F16, [1, 8, 8, 8])],
    )
    assert n.kind == "pool" and n.flops == 9 * 8 * 8 * 8  # one compare per tap per output
    assert n.bytes_read == 8 * 16 * 16 * 2 and n.bytes_written == 8 * 8 * 8 * 2


def test_depthwise_conv_is_a_cuda_core_stencil_and_grouped_conv_a_batched_gemm():
    dw = one(
        helper.make_node("Conv", ["x", "w"], ["y"], group=32, pads=[1] * 4),
        [("x", F16, [1, 32, 16, 16])],
        [("y", F16, [1, 32, 16, 16])],
        [weight("w", (32, 1, 3, 3))],
    )
    assert dw.kind == "stencil" and dw.flops == 2 * 32 * 16 * 16 * 9 and dw.gemm_mnk is None
    grouped = one(
        helper.make_node("Conv", ["x", "w"], ["y"], group=8, pads=[1] * 4),
        [("x", F16, [1, 64, 8, 8])],
        [("y", F16, [1, 64, 8, 8])],
        [weight("w", (64, 8, 3, 3))],
    )
    # 8 groups of (64 pixels) x (8 out channels) x (8 in channels x 9 taps)
    assert grouped.kind == "conv" and grouped.gemm_mnk == (64, 8, 72)
    assert grouped.flops == 2 * 64 * 8 * 72 * 8


def test_lstm_flops_per_timestep():
    t, i, h = 5, 16, 32
    n = one(
        helper.make_node("LSTM", ["x", "w", "r"], ["y"], hidden_size=h),
        [("x", F16, [t, 1, i])],
        [("y", F16, [t, 1, 1, h])],
        [weight("w", (1, 4 * h, i)), weight("r", (1, 4 * h, h))],
    )
    per_step = 2 * 4 * h * (i + h) + 32 * h  # gate GEMM + 32 pointwise FLOPs per hidden unit
    assert n.kind == "gemm" and n.flops == t * per_step and n.gemm_mnk == (1, 4 * h, i + h)


def test_resize_nms_and_qlinear_matmul_formulas():
    resize = one(
        helper.make_node("Resize", ["x", "", "scales"], ["y"], mode="linear"),
        [("x", F16, [1, 4, 8, 8])],
        [("y", F16, [1, 4, 16, 16])],
        [helper.make_tensor("scales", F32, [4], [1, 1, 2, 2])],
    )
    assert resize.kind == "resample" and resize.flops == 2 * 2**2 * 4 * 16 * 16  # 4 taps a MAC
    nms = one(
        helper.make_node("NonMaxSuppression", ["boxes", "scores"], ["sel"]),
        [("boxes", F32, [1, 100, 4]), ("scores", F32, [1, 2, 100])],
        [("sel", TensorProto.INT64, [None, 3])],
    )
    sort, iou = 100 * math.log2(100), 15 * 100 * 99 / 2  # per class: sort + pairwise IoU
    assert nms.kind == "select" and nms.flops == pytest.approx(2 * (sort + iou))
    assert nms.outputs[0].shape == (100, 3)  # upper bound: every box kept
    qmm = one(
        helper.make_node("QLinearMatMul", ["a", "as", "az", "b", "bs", "bz", "ys", "yz"], ["y"]),
        [("a", U8, [1, 4, 16])],
        [("y", U8, [1, 4, 8])],
        [weight("b", (16, 8), "uint8")]
        + [helper.make_tensor(n, F32, [], [0.1]) for n in ("as", "bs", "ys")]
        + [helper.make_tensor(n, U8, [], [0]) for n in ("az", "bz", "yz")],
    )
    assert qmm.kind == "gemm" and qmm.compute_dtype == "int8"
    assert qmm.flops == 2 * 4 * 8 * 16 + 2 * 4 * 8  # GEMM + requantize per output


def test_boxes_gathered_by_nms_selection_are_shaped():
    """A detector's tail, NMS -> Gather of the box column -> Gather of the boxes, was refused
    ("cannot resolve the shape"): onnx types NMS's output int64 [?, 3] itself, and the bound
    added beside that entry (as float) was never read when the Gathers were inferred again."""
    nodes = [
        helper.make_node("NonMaxSuppression", ["boxes", "scores"], ["sel"]),
        helper.make_node("Gather", ["sel", "col"], ["idx"], axis=1),
        helper.make_node("Gather", ["flat", "idx"], ["kept"]),
    ]
    trace = trace_onnx(model(
        nodes,
        [("boxes", F32, [1, 100, 4]), ("scores", F32, [1, 1, 100]), ("flat", F32, [100, 4])],
        [("kept", F32, [None, 4])],
        [helper.make_tensor("col", TensorProto.INT64, [], [2])],
    ))  # fmt: skip
    sel, idx, kept = (n.outputs[0] for n in trace)
    assert (sel.shape, idx.shape, kept.shape) == ((100, 3), (100,), (100, 4))
    assert sel.dtype == "int64"  # index bytes, not float ones


def test_roi_align_samples_each_bin_and_reads_only_what_it_samples():
    """A two-stage detector's ROI head (Faster R-CNN's box head): ratio^2 bilinear samples per
    output bin, and X is read only where sampled (4 taps a sample) when that is less than X."""
    n = one(
        helper.make_node("RoiAlign", ["x", "rois", "bi"], ["y"], output_height=7,
                         output_width=7, sampling_ratio=2),
        [("x", F32, [1, 8, 64, 64]), ("rois", F32, [4, 4]), ("bi", TensorProto.INT64, [4])],
        [("y", F32, [4, 8, 7, 7])],
    )  # fmt: skip
    samples = 4 * 8 * 7 * 7 * 2 * 2
    assert n.kind == "pool" and n.flops == (8 + 1) * samples  # 4 taps a MAC, then the mean
    assert n.outputs[0].shape == (4, 8, 7, 7)
    assert n.inputs[0].nbytes == samples * 4 * 4 < 8 * 64 * 64 * 4  # 4 fp32 taps a sample


def test_embed_layer_norm_reads_only_the_gathered_rows():
    vocab, hidden, seq = 1000, 16, 4
    n = one(
        helper.make_node(
            "EmbedLayerNormalization",
            ["ids", "", "word", "pos", "", "gamma", "beta"],
            ["y", "mask_index"],
            domain="com.microsoft",
        ),
        [("ids", TensorProto.INT32, [1, seq])],
        [("y", F16, [1, seq, hidden])],
        [weight(n, s) for n, s in (("word", (vocab, hidden)), ("pos", (512, hidden)))]
        + [weight("gamma", (hidden,)), weight("beta", (hidden,))],
        ms=True,
    )
    rows = seq * hidden * 2
    assert n.kind == "norm" and n.flops == (1 + 8) * seq * hidden
    assert {t.name: t.nbytes for t in n.inputs}["word"] == rows  # not the 32 kB table


def test_every_new_kind_lowers_and_prices_on_every_runtime():
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["c"], group=8, pads=[1] * 4),
        helper.make_node("HardSwish", ["c"], ["h"]),
        helper.make_node("MaxPool", ["h"], ["p"], kernel_shape=[2, 2], strides=[2, 2]),
        helper.make_node("Resize", ["p", "", "scales"], ["r"], mode="nearest"),
        helper.make_node("GlobalAveragePool", ["r"], ["y"]),
    ]
    m = model(
        nodes,
        [("x", F16, [1, 8, 16, 16])],
        [("y", F16, [1, 8, 1, 1])],
        [weight("w", (8, 1, 3, 3)), helper.make_tensor("scales", F32, [4], [1, 1, 2, 2])],
    )
    trace = trace_onnx(m)
    assert [n.kind for n in trace] == ["stencil", "elementwise", "pool", "resample", "reduce"]
    assert {n.kind for n in trace} <= KINDS
    prof = load_profile("jetson-agx-orin-64gb")
    mode = prof.mode(prof.default_power_mode)
    for runtime in RUNTIMES:
        kernels = lower(trace, runtime)
        times = KernelTable(kernels).times_s(prof, mode, 1000.0)
        assert len(kernels) == (4 if runtime.fuses else 5)  # HardSwish: the stencil's epilogue
        assert (times > 0).all()


@pytest.fixture
def unpriced(tmp_path):
    """Two ops without a cost function, three nodes: Det twice, RandomNormalLike once."""
    nodes = [
        helper.make_node("MaxPool", ["x"], ["p"], kernel_shape=[2, 2], strides=[2, 2]),
        helper.make_node("Det", ["p"], ["d"], name="det_a"),
        helper.make_node("Det", ["p"], ["d2"], name="det_b"),
        helper.make_node("RandomNormalLike", ["d"], ["r"], name="noise"),
        helper.make_node("Add", ["r", "d2"], ["y"]),
    ]
    path = tmp_path / "unpriced.onnx"
    save(model(nodes, [("x", F32, [1, 8, 16, 16])], [("y", F32, [1, 8])], opset=20), path)
    return path


def test_fallback_prices_and_counts_ops_without_a_cost_function(unpriced, capsys, monkeypatch):
    monkeypatch.setenv("ORIN_EMU_CACHE", str(unpriced.parent / "cache"))
    trace = trace_onnx(unpriced)
    det = next(n for n in trace if n.name == "det_a")
    assert det.kind == ops.FALLBACK_KIND and det.flops == 8  # 1 FLOP per output element
    assert det.bytes_read == 8 * 8 * 8 * 4  # every input read
    line = "3 ops of 2 kinds priced by fallback: Det (2), RandomNormalLike (1)"
    assert main([*EMULATE, "--onnx", str(unpriced)]) == 0
    assert line in capsys.readouterr().out
    assert main([*EMULATE, "--onnx", str(unpriced), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["fallback_ops"] == {"Det": 2, "RandomNormalLike": 1}
    assert any(w.startswith(line) for w in out["warnings"])


def test_strict_ops_refuses_in_one_line_with_exit_2(unpriced, capsys, monkeypatch):
    monkeypatch.setenv("ORIN_EMU_CACHE", str(unpriced.parent / "cache"))
    assert main([*EMULATE, "--onnx", str(unpriced), "--strict-ops"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "unpriced.onnx: cannot price op Det at node 'det_a': no cost function" in err


def test_a_fully_priced_graph_reports_no_fallback(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("ORIN_EMU_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "pool.onnx"
    nodes = [helper.make_node("MaxPool", ["x"], ["y"], kernel_shape=[2, 2], strides=[2, 2])]
    save(model(nodes, [("x", F16, [1, 8, 16, 16])], [("y", F16, [1, 8, 8, 8])]), path)
    assert main([*EMULATE, "--onnx", str(path), "--strict-ops", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["fallback_ops"] == {} and not any("fallback" in w for w in out["warnings"])
