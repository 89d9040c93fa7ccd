"""Each registry is the only list: the CLI's choices, the plugin's options and the README's tables
come from it, and an entry registered anywhere reaches all of them with no other edit."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import replace
from pathlib import Path

import onnx
import pytest
from test_graphs import matmul_model

from edgenav.commands.emulate import add_arguments
from edgenav.model.variant_table import VARIANTS
from orin_emu import docs, ops
from orin_emu.errors import EmuError
from orin_emu.formats import FORMATS, get_format, quantized_ops
from orin_emu.ir import TensorUse
from orin_emu.lowering import lower, reprice_weights
from orin_emu.onnx_trace import trace_onnx
from orin_emu.profile import list_profiles, load_profile
from orin_emu.pytest_plugin import emulate_summary, options
from orin_emu.runtime import NF4_KERNELS, RUNTIMES, get_runtime
from orin_emu.sim import SimConfig
from orin_emu.workload import WORKLOADS, Workload, WorkloadOptions, single_pass

README = Path(__file__).resolve().parents[2] / "README.md"


def cli_choices() -> dict[str, tuple]:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return {a.dest: tuple(a.choices) for a in parser._actions if a.choices}


def test_cli_choices_are_the_registries():
    assert cli_choices() == {
        "precision": FORMATS.names(),
        "runtime": RUNTIMES.names(),
        "workload": WORKLOADS.names(),
        "nf4_kernel": NF4_KERNELS,
        "variant": tuple(VARIANTS),
    }


def test_plugin_options_are_the_config_fields_and_names_go_through_the_registries(fake_model):
    sim, workload = options()
    assert set(sim) == {f.name for f in dataclasses.fields(SimConfig)} - {"profile"}
    assert set(workload) == {f.name for f in dataclasses.fields(WorkloadOptions)} - {"seed"}
    with pytest.raises(EmuError, match="unknown runtime 'tvm'; allowed: tensorrt, torch-eager"):
        emulate_summary(fake_model(), runtime="tvm", steps=1)
    with pytest.raises(EmuError, match="unknown workload 'chat'; allowed: nav-step"):
        emulate_summary(fake_model(), workload="chat", steps=1)


def test_readme_tables_are_generated_from_the_registries():
    text = README.read_text()
    assert docs.replace_section(text) == text, "run: python -m orin_emu.docs --write README.md"
    section = docs.tables()
    for name in (*list_profiles(), *FORMATS.names(), *RUNTIMES.names(), *WORKLOADS.names()):
        assert f"| `{name}`" in section


def test_one_quantized_op_list_and_one_name_per_format():
    assert quantized_ops() == {"MatMulBnb4", "MatMulNBits", "MatMulInteger",
                               "MatMulIntegerToFloat", "DynamicQuantizeMatMul", "QuantizeLinear",
                               "DequantizeLinear", "DynamicQuantizeLinear"}  # fmt: skip
    assert get_format("gptq4") is get_format("w4a16") and "gptq4" not in FORMATS.names()
    assert VARIANTS["gptq-4bit"].precision == "w4a16"
    assert {v.precision for v in VARIANTS.values()} <= set(FORMATS.names())


def test_a_registered_runtime_reaches_cli_lowering_and_the_simulator(fake_model):
    """What adding a runtime takes: one register call (here a throwaway one, removed after)."""
    graph = RUNTIMES.register(replace(get_runtime("tensorrt"), name="test-graphs", launch_us=1.0))
    try:
        assert "test-graphs" in cli_choices()["runtime"]
        model = fake_model()
        fast = emulate_summary(model, runtime="test-graphs", steps=5, thermal=False, jitter=0.0)
        trt = emulate_summary(model, runtime="tensorrt", steps=5, thermal=False, jitter=0.0)
        assert fast["latency_ms"]["mean"] < trt["latency_ms"]["mean"]  # cheaper launches
        assert "`test-graphs`" in docs.tables()
        assert graph.fuses and not graph.splits_nf4("fused")
    finally:
        RUNTIMES.unregister("test-graphs")
    assert "test-graphs" not in RUNTIMES


def test_a_registered_workload_and_format_need_no_other_edit(tmp_path):
    path = tmp_path / "mm.onnx"
    onnx.save(matmul_model(m=64, k=256, n=512), path)
    WORKLOADS.register(Workload("test-forward", single_pass))
    half = FORMATS.register(replace(get_format("w8a16"), name="test-w8-alias"), aliases=("t8",))
    try:
        choices = cli_choices()
        assert "test-forward" in choices["workload"] and "test-w8-alias" in choices["precision"]
        run = dict(workload="test-forward", steps=2, thermal=False, jitter=0.0)
        int8 = emulate_summary(str(path), precision="t8", **run)
        fp16 = emulate_summary(str(path), precision="fp16", **run)
        assert int8["memory"]["weights_gb"] * 1e9 == 256 * 512 + 512 * 2  # codes + FP16 scales
        assert fp16["memory"]["weights_gb"] * 1e9 == 256 * 512 * 2 and get_format("t8") is half
    finally:
        WORKLOADS.unregister("test-forward")
        FORMATS.unregister("test-w8-alias")
    with pytest.raises(EmuError, match="unknown precision 't8'"):
        get_format("t8")


def test_a_registered_op_cost_prices_a_graph_without_other_edits(tmp_path):
    from onnx import TensorProto, helper, save

    graph = helper.make_graph(
        [helper.make_node("Det", ["x"], ["y"])],
        "det",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT16, [8, 16, 16])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT16, [8])],
    )
    path = tmp_path / "det.onnx"
    save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)]), path)
    (node,) = trace_onnx(path)  # no cost function: the memory-bound fallback
    assert node.kind == ops.FALLBACK_KIND and node.flops == 8
    with pytest.raises(EmuError, match="cannot price op Det at node 'Det_0'"):
        trace_onnx(path, strict_ops=True)

    @ops.register("Det")
    def _det(node: ops.NodeView) -> ops.Cost:
        n = node.inp(0).shape[-1]  # LU decomposition: 2/3 n^3 FLOPs per matrix
        return ops.Cost("reduce", 2 / 3 * n**3 * ops.numel(node.out()))

    try:
        (node,) = trace_onnx(path, strict_ops=True)
        (kernel,) = lower([node], get_runtime("torch-eager"))
        assert kernel.kind == "reduce" and kernel.flops == pytest.approx(2 / 3 * 16**3 * 8)
        assert kernel.bytes_read == 8 * 16 * 16 * 2
    finally:
        del ops.REGISTRY[("", "Det")]


def test_duplicate_names_are_refused():
    with pytest.raises(EmuError, match="registered twice"):
        RUNTIMES.register(get_runtime("mlc"))
    with pytest.raises(EmuError, match="registered twice"):
        FORMATS.register(replace(get_format("fp16"), name="gptq4"))


def test_every_format_reprices_and_every_profile_loads():
    w = TensorUse("w", (64, 32), "float16", 64 * 32 * 2, True)
    for fmt in FORMATS:
        stored = fmt.stored(w, 32, 64, True)
        assert sum(t.nbytes for t in stored) <= w.nbytes and reprice_weights([], fmt) == []
    for name in list_profiles():
        assert load_profile(name).name == name
