"""NF4 through bitsandbytes: codebook, byte layout, absmax, stored bytes, LoRA on top."""

import bitsandbytes.functional as bnbf
import numpy as np
import pytest
import torch
from test_quant_toys import toy
from torch import nn

from edgenav.errors import EdgeNavError
from edgenav.quant import (
    NF4_CODE,
    add_lora,
    lora_layers,
    merge_lora,
    model_weight_bytes,
    nf4_module_bytes,
    nf4_stored_bytes,
    nf4_weight,
    quantize_model_nf4,
    stored_bytes,
)


def reference_nf4(w: np.ndarray, bs: int):
    """The reference's NF4: blockwise absmax, nearest code (ties low), high nibble first."""
    flat = w.reshape(-1).astype(np.float32)
    pad = (-flat.size) % bs
    blocks = np.concatenate([flat, np.zeros(pad, np.float32)]).reshape(-1, bs)
    absmax = np.abs(blocks).max(1)
    x = np.clip(blocks / absmax[:, None], -1, 1).reshape(-1)[: flat.size]
    codes = np.abs(x[:, None] - np.array(NF4_CODE, np.float32)[None]).argmin(1).astype(np.uint8)
    codes = np.concatenate([codes, np.zeros(codes.size % 2, np.uint8)])
    return (codes[0::2] << 4) | codes[1::2], absmax


def test_codebook_is_bitsandbytes_nf4():
    assert np.allclose(bnbf.get_4bit_type("nf4", device="cpu").numpy(), NF4_CODE, atol=0, rtol=0)


@pytest.mark.parametrize("shape", [(64, 128), (24, 40)])  # 24*40 = 960: a partial last block
def test_bytes_and_absmax_match_reference(shape):
    torch.manual_seed(1)
    lin = nn.Linear(shape[1], shape[0], bias=False)
    model = nn.Sequential(lin)
    quantize_model_nf4(model, double_quant=False)
    qw = nf4_weight(model[0])
    packed, absmax = reference_nf4(lin.weight.detach().numpy(), 64)
    assert qw.packed.dtype == torch.uint8 and qw.packed.numel() == (shape[0] * shape[1] + 1) // 2
    assert np.array_equal(qw.packed.numpy(), packed)
    assert np.allclose(qw.absmax.numpy(), absmax, rtol=1e-7, atol=0)
    deq = bnbf.dequantize_4bit(model[0].weight.data, model[0].weight.quant_state)
    assert torch.equal(qw.dequantize(), deq)


def test_double_quant_absmax_and_forward_exact():
    model = toy()
    w = model.q_proj.weight.detach().clone()
    quantize_model_nf4(model, skip=("head",))
    assert model.is_loaded_in_4bit and type(model.head) is nn.Linear
    assert model.q_proj.weight.quant_state.nested  # double quant on
    qw = nf4_weight(model.q_proj)
    _, absmax = reference_nf4(w.numpy(), 64)
    # 8-bit dynamic code on (absmax - mean): small relative error, not exact.
    assert np.abs(qw.absmax.numpy() / absmax - 1).max() < 0.02
    x = torch.randn(3, 128)
    with torch.no_grad():
        y = model.q_proj(x)
        y2 = model.q_proj(x)  # second forward: no in-place repack changed anything
    ref = x @ qw.dequantize().T + model.q_proj.bias
    assert torch.allclose(y, ref, atol=1e-5) and torch.equal(y, y2)
    assert torch.equal(nf4_weight(model.q_proj).packed, qw.packed)
    rel = (qw.dequantize() - w).norm() / w.norm()
    assert 0.05 < rel < 0.15  # 4-bit: about 10% relative weight error


def test_cpu_repack_trap_is_caught():
    """With bitsandbytes' AVX512-BF16 path on, an eval forward repacks the bytes in place
    (bitsandbytes >= 0.50 repacks whenever the module flag is set, whatever the CPU)."""
    model = quantize_model_nf4(toy(), targets=("q_proj",), cpu_repack=True)
    before = nf4_weight(model.q_proj)
    with torch.no_grad():
        model.q_proj(torch.randn(2, 128))
    if getattr(model.q_proj.weight.quant_state, "packing_format_for_cpu", False):
        with pytest.raises(EdgeNavError, match="repacked"):
            nf4_weight(model.q_proj)
    else:
        assert torch.equal(nf4_weight(model.q_proj).packed, before.packed)


def test_stored_bytes_exact():
    model = quantize_model_nf4(toy(), skip=("head",))
    for mod in (model.q_proj, model.down_proj):
        n = mod.weight.quant_state.shape.numel()
        assert nf4_module_bytes(mod) == nf4_stored_bytes(n) == nf4_weight(mod).stored_bytes()
    n = 4096 * 4096
    overhead_bits = (nf4_stored_bytes(n) - n / 2) * 8 / n
    assert abs(overhead_bits - 0.127) < 0.001
    assert nf4_stored_bytes(n, double_quant=False) - n // 2 == 4 * n // 64  # 0.5 bit/param


def test_model_weight_bytes():
    model = add_lora(quantize_model_nf4(toy(), skip=("head",)), r=8, alpha=16)
    shapes = [(128, 128)] * 4 + [(384, 128)] * 2 + [(128, 384)]
    lora = 2 * 8 * (128 + 128)  # A [8, 128] + B [128, 8] on q and v
    floats = 128 + 4 * 128 + 4 + lora  # q bias, head weight + bias, adapters
    expect = sum(nf4_stored_bytes(n * k) for n, k in shapes) + 4 * floats
    assert model_weight_bytes(model) == expect
    assert stored_bytes("nf4", 4096, 4096) == nf4_stored_bytes(4096 * 4096)
    assert stored_bytes("gptq4", 4096, 4096) == 4096 * 2048 + 4096 * 32 * 2 + 4096 * 16
    assert stored_bytes("w8a8", 4096, 4096) == 4096 * 4096 + 4 * 4096 + 4
    with pytest.raises(EdgeNavError, match="unknown scheme"):
        stored_bytes("int3", 8, 8)


def test_unknown_target_is_an_error():
    with pytest.raises(EdgeNavError, match="no nn.Linear"):
        quantize_model_nf4(toy(), targets=("nope",))
    with pytest.raises(EdgeNavError, match="not found"):
        add_lora(toy(), targets=("nope",))


@pytest.mark.parametrize("nf4", [False, True])
def test_lora_at_init_equals_base(nf4):
    model = toy()
    if nf4:
        quantize_model_nf4(model, skip=("head",))
    x = torch.randn(5, 128)
    with torch.no_grad():
        base = model(x)
    add_lora(model, r=64, alpha=16)
    layers = lora_layers(model)
    assert [n for n, _ in layers] == ["q_proj", "v_proj"]
    for _, layer in layers:
        assert layer.scaling["default"] == 16 / 64
        assert type(layer).__module__.endswith("bnb" if nf4 else "layer")
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable and all("lora_" in n for n in trainable)
    with torch.no_grad():
        assert torch.equal(model(x), base)


def test_lora_output_formula_and_merge():
    model = add_lora(toy(), r=8, alpha=16)
    torch.manual_seed(3)
    for _, layer in lora_layers(model):
        nn.init.normal_(layer.lora_B["default"].weight, std=0.05)
    x = torch.randn(5, 128)
    q = model.q_proj
    with torch.no_grad():
        expect = q.base_layer(x) + 2.0 * q.lora_B["default"](q.lora_A["default"](x))
        assert torch.allclose(q(x), expect, atol=1e-6)
        adapted = model(x)
        merge_lora(model)
        assert type(model.q_proj) is nn.Linear and not lora_layers(model)
        assert torch.allclose(model(x), adapted, atol=1e-5)
