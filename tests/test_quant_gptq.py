"""GPTQ 4-bit: beats round-to-nearest on the same data, exact packed storage and forward."""

import pytest
import torch
from test_quant_toys import inputs, toy

from edgenav.errors import EdgeNavError
from edgenav.quant import GPTQLinear, gptq_quantize, gptq_quantize_model, rtn_quantize
from edgenav.quant.gptq import pack_nibbles, unpack_nibbles


def synthetic(n=4096, k=512, out=256, seed=0):
    """Correlated inputs with log-normal channel scales, as hidden states have."""
    g = torch.Generator().manual_seed(seed)
    mix = torch.randn(k, k, generator=g) / k**0.5
    scales = torch.exp(torch.randn(k, generator=g))
    x = (torch.randn(n, k, generator=g) @ mix) * scales
    return x, torch.randn(out, k, generator=g) / k**0.5


def out_err(x, w, qw):
    return ((x @ qw.dequantize().T - x @ w.T).norm() / (x @ w.T).norm()).item()


def test_pack_low_nibble_first_round_trip():
    codes = torch.tensor([[1, 2, 3, 15, 7]], dtype=torch.uint8)
    packed = pack_nibbles(codes)
    assert packed.tolist() == [[0x21, 0xF3, 0x07]]
    assert torch.equal(unpack_nibbles(packed, 5), codes)


@pytest.mark.parametrize(
    ("group", "act_order", "rtn_max", "gptq_max"),
    [(-1, False, 0.13, 0.085), (128, False, 0.115, 0.075), (128, True, 0.115, 0.06)],
)
def test_gptq_beats_rtn_on_synthetic_data(group, act_order, rtn_max, gptq_max):
    x, w = synthetic()
    h = 2 / x.shape[0] * x.double().T @ x.double()
    e_rtn = out_err(x, w, rtn_quantize(w, group))
    e_gptq = out_err(x, w, gptq_quantize(w, h, group, act_order))
    # Measured: per-row 0.122 -> 0.081; group 128: 0.109 -> 0.072 (0.057 with act_order).
    assert e_gptq < 0.75 * e_rtn and e_rtn < rtn_max and e_gptq < gptq_max


def test_grid_storage_and_dead_columns():
    x, w = synthetic(n=512, k=256, out=64)
    x[:, 7] = 0  # dead input column
    h = 2 / x.shape[0] * x.double().T @ x.double()
    qw = gptq_quantize(w, h, 128)
    codes, deq = qw.codes(), qw.dequantize()
    assert int(codes.max()) <= 15 and qw.scales.dtype == torch.float16
    assert torch.all(deq[:, 7] == 0)
    # asymmetric min-max grid per (row, group), range including 0
    g0 = w[:, :128]
    step = (g0.max(1).values.clamp(min=0) - g0.min(1).values.clamp(max=0)) / 15
    assert torch.allclose(qw.scales[:, 0].float(), step, rtol=1e-3)
    assert qw.stored_bytes() == 64 * 256 // 2 + 64 * 2 * 2 + 64 * 1  # codes + fp16 scales + zeros
    lin = GPTQLinear(qw)
    xs = torch.randn(3, 256)
    assert torch.equal(lin(xs), xs @ deq.T)


def test_model_sequential_gptq_beats_rtn():
    calib = [inputs(8, 32, 128, seed=s) for s in range(4)]
    held = inputs(8, 32, 128, seed=99)
    with torch.no_grad():
        ref = toy()(held)
    calls = []
    model = toy()
    gptq_quantize_model(model, calib, group_size=128, skip=("head",),
                        forward=lambda m, b: calls.append(1) or m(b))  # fmt: skip
    rtn = gptq_quantize_model(toy(), calib, group_size=128, skip=("head",), method="rtn")
    assert sum(isinstance(m, GPTQLinear) for m in model.modules()) == 7
    assert len(calls) == 4 * 4  # groups: (q,k,v), (o), (gate,up), (down)
    with torch.no_grad():
        e_gptq = ((model(held) - ref).norm() / ref.norm()).item()
        e_rtn = ((rtn(held) - ref).norm() / ref.norm()).item()
    assert e_gptq < 0.9 * e_rtn


def test_bad_arguments():
    with pytest.raises(EdgeNavError, match="group_size"):
        gptq_quantize_model(toy(), [], group_size=0)
    with pytest.raises(EdgeNavError, match="calibration"):
        gptq_quantize_model(toy(), [])
