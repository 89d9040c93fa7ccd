"""INT8 weights and activations (w8a8), post-training, implemented here with real integer math.

Weights: symmetric int8 per output channel, scale = max|W[n, :]| / 127 (codes in -127..127, as
TensorRT wants). Activations, two paths:
  * static (the calibrated `int8-ptq` path): one symmetric int8 scale per linear input, fixed
    after `calibrate` runs sample data through the float model. Clip choice: "minmax" (max |x|,
    no clipping, rare outliers waste the range), "percentile" (99.99th percentile of |x|: clips
    them, which hurts when they carry signal) or "mse" (default: the clip minimising expected
    squared error, rounding noise below the clip plus saturation error above it). On the test's
    spiky activations the toy block's output error is minmax 0.113, percentile 0.201, mse 0.093
    (dynamic 0.073). Exported as QuantizeLinear/DequantizeLinear (QDQ), the TensorRT form.
  * dynamic (the no-calibration path): scale and zero point from each input's own min/max at
    run time, asymmetric uint8 exactly as onnxruntime's DynamicQuantizeLinear; exported as
    DynamicQuantizeLinear + MatMulInteger (what `quantize_dynamic` emits). Costs a reduction
    per call and cannot be folded into a TensorRT INT8 engine the way static QDQ can.
QuantLinear multiplies int8 x int8 -> int32 with torch._int_mm, then rescales in float.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import torch
from torch import nn
from tqdm import tqdm

from edgenav.errors import EdgeNavError
from edgenav.quant.modules import replace_module, select_linears

QMAX = 127
HIST_BINS = 2048


def int8_stored_bytes(n: int, k: int, static: bool = True) -> int:
    """int8 codes + a float32 scale per output channel (+ the float32 activation scale)."""
    return n * k + 4 * n + (4 if static else 0)


@dataclass(frozen=True)
class Int8Weight:
    """W[n, k] = w_scale[n] * qweight[n, k]; act_scale None means dynamic activations."""

    qweight: torch.Tensor  # int8 [N, K]
    w_scale: torch.Tensor  # float32 [N]
    act_scale: float | None
    shape: tuple[int, int]

    @property
    def scheme(self) -> str:
        return "w8a8" if self.act_scale is not None else "w8a8-dynamic"

    def dequantize(self) -> torch.Tensor:
        return self.qweight.float() * self.w_scale[:, None]

    def stored_bytes(self) -> int:
        return int8_stored_bytes(*self.shape, self.act_scale is not None)


def quantize_weight_int8(weight: torch.Tensor, act_scale: float | None = None) -> Int8Weight:
    w = weight.detach().float()
    scale = w.abs().amax(dim=1) / QMAX
    scale = torch.where(scale == 0, torch.ones_like(scale), scale)
    q = torch.clamp(torch.round(w / scale[:, None]), -QMAX, QMAX).to(torch.int8)
    return Int8Weight(q, scale, act_scale, tuple(w.shape))


def quantize_static(x: torch.Tensor, scale: float) -> torch.Tensor:
    """Symmetric int8 codes of x (round half to even, as ONNX QuantizeLinear)."""
    return torch.clamp(torch.round(x / scale), -128, 127).to(torch.int8)


def quantize_dynamic(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ONNX DynamicQuantizeLinear: uint8 codes, scale and zero point from x's own range."""
    lo, hi = x.min().clamp(max=0), x.max().clamp(min=0)
    scale = (hi - lo) / 255
    scale = torch.where(scale == 0, torch.ones_like(scale), scale)
    zero = torch.clamp(torch.round(-lo / scale), 0, 255)
    q = torch.clamp(torch.round(x / scale) + zero, 0, 255).to(torch.uint8)
    return q, scale, zero


def int8_matmul(xq: torch.Tensor, qweight: torch.Tensor) -> torch.Tensor:
    """int8 [M, K] x int8 [N, K]^T -> int32 [M, N] (exact)."""
    return torch._int_mm(xq, qweight.t())


class QuantLinear(nn.Module):
    """W8A8 linear: quantize the input, integer matmul, rescale, add the float bias."""

    def __init__(self, qw: Int8Weight, bias: torch.Tensor | None = None):
        super().__init__()
        self.out_features, self.in_features = qw.shape
        self.register_buffer("qweight", qw.qweight)
        self.register_buffer("w_scale", qw.w_scale)
        scale = None if qw.act_scale is None else torch.tensor(float(qw.act_scale))
        self.register_buffer("act_scale", scale)
        self.register_buffer("bias", None if bias is None else bias.detach().float().clone())

    @classmethod
    def empty(cls, out_features: int, in_features: int, static: bool, bias: bool):
        """Right-shaped zero buffers, to load a checkpoint into."""
        qw = Int8Weight(
            torch.zeros(out_features, in_features, dtype=torch.int8),
            torch.ones(out_features),
            1.0 if static else None,
            (out_features, in_features),
        )
        return cls(qw, torch.zeros(out_features) if bias else None)

    @property
    def quantized(self) -> Int8Weight:
        scale = None if self.act_scale is None else float(self.act_scale)
        return Int8Weight(self.qweight, self.w_scale, scale, (self.out_features, self.in_features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x2 = x.reshape(-1, self.in_features).float()
        if self.act_scale is not None:
            acc = int8_matmul(quantize_static(x2, float(self.act_scale)), self.qweight)
            x_scale = self.act_scale
        else:
            xq, x_scale, zero = quantize_dynamic(x2)
            # (xq - zero) spans -255..255: shift to int8 and correct with the weight row sums.
            shifted = (xq.to(torch.int16) - 128).to(torch.int8)
            rowsum = self.qweight.sum(dim=1, dtype=torch.int32)
            acc = int8_matmul(shifted, self.qweight) + (128 - zero.to(torch.int32)) * rowsum
        y = acc.float() * (x_scale * self.w_scale)
        if self.bias is not None:
            y = y + self.bias
        return y.reshape(*x.shape[:-1], self.out_features).to(x.dtype)

    def extra_repr(self) -> str:
        mode = "static" if self.act_scale is not None else "dynamic"
        return f"in={self.in_features}, out={self.out_features}, w8a8 {mode}"


# ----------------------------------------------------------------------------- calibration
def _clip_minmax(hist, edges, amax, opt):
    return amax


def _clip_percentile(hist, edges, amax, opt):
    cdf = torch.cumsum(hist, 0) / hist.sum()
    i = int(torch.searchsorted(cdf, torch.tensor(opt.get("percentile", 99.99) / 100)))
    return float(edges[min(i + 1, len(edges) - 1)])


def _clip_mse(hist, edges, amax, opt):
    centers = (edges[:-1] + edges[1:]) / 2
    clips = edges[1:][:: max(1, len(centers) // 256)]
    step = clips[:, None] / QMAX
    noise = torch.where(centers[None] <= clips[:, None], step**2 / 12, 0.0)
    sat = torch.clamp(centers[None] - clips[:, None], min=0) ** 2
    err = ((noise + sat) * hist[None]).sum(1)
    return float(clips[int(torch.argmin(err))])


CLIP_METHODS: dict[str, Callable] = {
    "minmax": _clip_minmax,
    "percentile": _clip_percentile,
    "mse": _clip_mse,
}


def _collect(model, linears, batches, forward, fn):
    handles = [m.register_forward_pre_hook(lambda _m, a, n=n: fn(n, a[0])) for n, m in linears]
    try:
        with torch.no_grad():
            for batch in tqdm(batches, desc="int8 calib", disable=None, leave=False):
                forward(model, batch)
    finally:
        for h in handles:
            h.remove()


def calibrate(
    model: nn.Module,
    batches: Iterable,
    method: str = "mse",
    targets: Iterable[str] | None = None,
    skip: Iterable[str] = (),
    forward=None,
    **options,
) -> dict[str, float]:
    """Static activation scales {linear name: scale} from the float model on `batches`.

    Two passes: max |x| per linear input, then a |x| histogram (2048 bins up to that max) from
    which `method` picks the clip; scale = clip / 127. options: percentile=99.99 (percentile).
    """
    if method not in CLIP_METHODS:
        raise EdgeNavError(f"calibrate: unknown method {method!r} (known: {list(CLIP_METHODS)})")
    batches = list(batches)
    if not batches:
        raise EdgeNavError("calibrate: no calibration batches")
    forward = forward or (lambda m, b: m(b))
    linears = select_linears(model, targets, skip)
    amax: dict[str, float] = {}

    def peak(n, x):
        amax[n] = max(amax.get(n, 0.0), float(x.abs().max()))

    _collect(model, linears, batches, forward, peak)
    missing = [n for n, _ in linears if n not in amax]
    if missing:
        raise EdgeNavError(f"calibrate: linears {missing[:3]} never ran on the batches")
    hists = {n: torch.zeros(HIST_BINS, dtype=torch.float64) for n in amax}

    def add(n, x):
        top = max(amax[n], 1e-12)
        hists[n] += torch.histc(x.detach().abs().float(), HIST_BINS, 0, top).double()

    _collect(model, linears, batches, forward, add)
    scales = {}
    for n, hist in hists.items():
        edges = torch.linspace(0, max(amax[n], 1e-12), HIST_BINS + 1, dtype=torch.float64)
        clip = CLIP_METHODS[method](hist, edges, amax[n], options)
        scales[n] = max(clip, 1e-12) / QMAX
    return scales


def quantize_model_int8(
    model: nn.Module,
    act_scales: dict[str, float] | None = None,
    targets: Iterable[str] | None = None,
    skip: Iterable[str] = (),
) -> nn.Module:
    """Replace the selected nn.Linear modules in place by QuantLinear.

    act_scales from `calibrate` give static activations (every selected linear needs one);
    None gives dynamic activations.
    """
    chosen = select_linears(model, targets, skip)
    if not chosen:
        raise EdgeNavError(f"quantize_model_int8: no nn.Linear matches targets={targets}")
    if act_scales is not None:
        missing = [n for n, _ in chosen if n not in act_scales]
        if missing:
            raise EdgeNavError(f"quantize_model_int8: no activation scale for {missing[:3]}")
    for name, lin in chosen:
        scale = None if act_scales is None else act_scales[name]
        replace_module(model, name, QuantLinear(quantize_weight_int8(lin.weight, scale), lin.bias))
    return model
