"""Peak memory: liveness over the kernel order, KV cache, weights per instance, and the sum."""

from __future__ import annotations

from dataclasses import replace

import pytest

from orin_emu.formats import get_format
from orin_emu.ir import Kernel, TensorUse
from orin_emu.memory import activation_peak, kv_outputs, plan_memory
from orin_emu.pricing import PassKernels
from orin_emu.profile import load_profile
from orin_emu.runtime import get_runtime
from orin_emu.workload import WorkloadOptions, build_plan


def _t(name, nbytes, shape=(1, 1, 1)):
    return TensorUse(name, shape, "float16", nbytes)


def _k(name, ins, outs):
    return Kernel(name, "elementwise", 0.0, 0.0, 0.0, 0.0, inputs=tuple(ins), outputs=tuple(outs))


def test_liveness_frees_after_last_reader_and_carries_results():
    x, a, b, c = _t("x", 10), _t("a", 100), _t("b", 200), _t("c", 50)
    chain = [_k("k1", [x], [a]), _k("k2", [a], [b]), _k("k3", [b], [c])]
    assert activation_peak([chain], [False]) == 300  # a and b alive together at k2
    d = _t("d", 400)
    nxt = [_k("k4", [_t("c", 50)], [d])]
    assert activation_peak([chain, nxt], [False, False]) == 450  # c lives through the next pass
    kv = [_k("attn", [a], [_t("y", 8), _t("present_key", 1000, (1, 2, 3, 4))])]
    assert [t.name for t in kv_outputs(kv)] == ["present_key"]
    assert activation_peak([kv], [True]) == 8  # the cache is not an activation


@pytest.mark.parametrize("precision", ["fp16", "nf4"])
def test_peak_memory_decomposition_adds_up(precision, fake_model):
    profile = load_profile("jetson-agx-orin-64gb")
    model = fake_model(layers=8, d=512, exits=(2, 4, 6), vision_tokens=64, prompt=8)
    plan = build_plan(
        "nav-step",
        model,
        WorkloadOptions(steps=4, exit_layers=(2, 4, 6), exit_probs=(0.2, 0.2, 0.2)),
    )
    setting = (get_runtime("tensorrt"), get_format(precision), "bnb")
    kernels = PassKernels(model, plan, *setting)
    mem = plan_memory(model, plan, *setting, profile)
    d, seq = 512, 64 + 8
    layer_w = (3 * d * d + d * d + 4 * d * d + 4 * d * d) * model.WEIGHT_BYTES[precision]
    assert mem.weights_by_segment["decoder"] == pytest.approx(8 * layer_w, abs=16)
    assert "lm_head" not in mem.weights_by_segment  # nav-step never runs the LM head
    assert mem.kv_cache_bytes == 8 * 2 * (8 * seq * (d // 8) * 2)  # layers x (K, V)
    assert mem.runtime_bytes == int(profile.cuda_reserved_gb * 1e9)
    assert (
        0
        < mem.activations_bytes
        < sum(
            t.nbytes for c in plan.chunks for p in c.passes for k in kernels(p) for t in k.outputs
        )
    )
    total = mem.weights_bytes + mem.activations_bytes + mem.kv_cache_bytes + mem.runtime_bytes
    assert mem.total_bytes == total and mem.fits
    small = replace(profile, dram_gb=profile.os_reserved_gb + profile.cuda_reserved_gb + 0.001)
    assert not plan_memory(model, plan, *setting, small).fits


def test_kv_cache_grows_with_generated_tokens(fake_model):
    profile = load_profile("jetson-agx-orin-64gb")
    model = fake_model()
    sizes = []
    for new in (4, 40):
        plan = build_plan(
            "llm-decode", model, WorkloadOptions(steps=1, prompt_tokens=16, new_tokens=new)
        )
        mem = plan_memory(model, plan, get_runtime("mlc"), get_format("w4a16"), "bnb", profile)
        sizes.append(mem.kv_cache_bytes)
    per_token = 8 * 2 * 8 * 64 * 2  # layers x (K, V) x heads x head_dim x fp16
    assert sizes[1] - sizes[0] == 36 * per_token


def _tied(model):
    """``model`` with lm_head tied to the embedding table (tie_word_embeddings)."""
    segs = tuple(
        replace(s, shares_weights_with="embed") if s.role == "lm_head" else s
        for s in model.manifest.segments
    )
    model.manifest = replace(model.manifest, segments=segs)
    return model


@pytest.mark.parametrize(
    ("runtime", "precision", "own_copy"),
    [("mlc", "w4a16", True), ("tensorrt", "w4a16", False), ("mlc", "fp16", False)],
)
def test_tied_head_quantized_copy_is_counted(fake_model, runtime, precision, own_copy):
    """MLC quantizes lm_head, so a tied head's GEMM reads a 4-bit copy of the FP16 gather table
    every token: it must be in the weights (it was in no memory figure); a head kept FP16
    (TensorRT, or FP16 weights) reads the table itself."""
    profile = load_profile("jetson-agx-orin-64gb")
    model = _tied(fake_model())
    plan = build_plan("llm-decode", model, WorkloadOptions(steps=1, prompt_tokens=8, new_tokens=4))
    fmt = get_format(precision)
    mem = plan_memory(model, plan, get_runtime(runtime), fmt, "bnb", profile)
    head = 32000 * 512 * model.WEIGHT_BYTES[precision]
    if own_copy:
        assert mem.weights_by_segment["lm_head"] == pytest.approx(head, abs=16)
    else:
        assert "lm_head" not in mem.weights_by_segment
    assert mem.weights_bytes == sum(mem.weights_by_segment.values())
