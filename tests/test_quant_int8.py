"""W8A8: per-channel int8 weights, static (calibrated) and dynamic activations, integer math."""

import pytest
import torch
from test_quant_toys import inputs, toy

from edgenav.errors import EdgeNavError
from edgenav.quant import (
    QuantLinear,
    calibrate,
    quantize_model_int8,
    quantize_weight_int8,
)
from edgenav.quant.int8 import quantize_dynamic


def test_weight_per_channel_symmetric():
    torch.manual_seed(0)
    w = torch.randn(32, 64) * torch.linspace(0.1, 3, 32)[:, None]
    qw = quantize_weight_int8(w)
    assert qw.qweight.dtype == torch.int8 and int(qw.qweight.abs().max()) == 127
    assert torch.allclose(qw.w_scale, w.abs().amax(1) / 127)
    assert torch.all((qw.dequantize() - w).abs() <= qw.w_scale[:, None] / 2 + 1e-7)
    assert qw.stored_bytes() == 32 * 64 + 4 * 32


def test_static_forward_is_integer_math():
    torch.manual_seed(1)
    lin = torch.nn.Linear(96, 40)
    x = torch.randn(7, 96)
    s = float(x.abs().max()) / 127
    q = QuantLinear(quantize_weight_int8(lin.weight, s), lin.bias)
    xq = torch.clamp(torch.round(x / s), -128, 127).long()
    acc = xq @ q.qweight.long().T  # exact integer reference
    expect = acc.double() * s * q.w_scale.double() + lin.bias.double()
    with torch.no_grad():
        assert torch.allclose(q(x).double(), expect, rtol=1e-6, atol=1e-6)
        assert ((q(x) - lin(x)).norm() / lin(x).norm()) < 0.02


def test_dynamic_forward_matches_dynamicquantizelinear_math():
    torch.manual_seed(2)
    lin = torch.nn.Linear(96, 40, bias=False)
    x = torch.randn(3, 4, 96) + 0.5  # asymmetric range: non-trivial zero point
    q = QuantLinear(quantize_weight_int8(lin.weight), None)
    xq, xs, xz = quantize_dynamic(x.reshape(-1, 96))
    assert xq.dtype == torch.uint8 and 0 < int(xz) < 255
    acc = (xq.long() - int(xz)) @ q.qweight.long().T
    expect = (acc.double() * float(xs) * q.w_scale.double()).reshape(3, 4, 40)
    with torch.no_grad():
        assert torch.allclose(q(x).double(), expect, rtol=1e-6, atol=1e-6)


def heavy_tailed(seed):
    """Rare large spikes on top of correlated activations: min-max wastes its range on them."""
    x = inputs(8, 32, 128, seed=seed)
    g = torch.Generator().manual_seed(seed)
    spikes = torch.rand(x.shape, generator=g) < 5e-4
    return torch.where(spikes, x * 30, x)


def test_calibration_methods():
    batches = [heavy_tailed(s) for s in range(3)]
    model = toy()
    scales = {
        m: calibrate(model, batches, m, skip=("head",)) for m in ("minmax", "percentile", "mse")
    }
    amax = max(float(b.abs().max()) for b in batches)
    assert scales["minmax"]["q_proj"] == pytest.approx(amax / 127, rel=1e-6)
    assert set(scales["mse"]) == {"q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj",
                                  "down_proj"}  # fmt: skip
    for m in ("percentile", "mse"):
        assert scales[m]["q_proj"] < scales["minmax"]["q_proj"]


def test_calibrated_static_beats_minmax_and_dynamic_is_close():
    calib, held = [heavy_tailed(s) for s in range(3)], heavy_tailed(50)
    with torch.no_grad():
        ref = toy()(held)

    def err(model):
        with torch.no_grad():
            return ((model(held) - ref).norm() / ref.norm()).item()

    errs = {}
    for method in ("minmax", "mse"):
        scales = calibrate(toy(), calib, method, skip=("head",))
        errs[method] = err(quantize_model_int8(toy(), scales, skip=("head",)))
    errs["dynamic"] = err(quantize_model_int8(toy(), None, skip=("head",)))
    # Measured: minmax 0.113, mse 0.093, dynamic 0.073 (per-tensor int8 on spiky activations).
    assert errs["mse"] < 0.9 * errs["minmax"] and errs["dynamic"] < errs["minmax"]


def test_bad_input():
    with pytest.raises(EdgeNavError, match="unknown method"):
        calibrate(toy(), [inputs(2, 128)], "entropy")
    with pytest.raises(EdgeNavError, match="no activation scale"):
        quantize_model_int8(toy(), {"q_proj": 0.1})
