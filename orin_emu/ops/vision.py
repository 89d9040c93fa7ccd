"""Vision operators: convolutions of every kind, pooling, resampling, detection post-processing.

Kinds, and how the runtimes lower them (``orin_emu.lowering``):

* ``conv``: on tensor cores as an implicit GEMM, (M, N, K) = (output pixels, C_out / group,
  C_in / group x kernel), one GEMM per group (the pricer recovers the group count from the
  FLOPs); bias, activation and residual fuse into it as an epilogue under TensorRT and MLC.
* ``stencil``: a grouped conv with fewer than ``TENSOR_CORE_MIN_N`` output channels per group
  (depthwise): cuDNN/TensorRT run those as CUDA-core stencils, not as GEMMs whose 1-column tiles
  would waste the tensor pipe; epilogues fuse into it as into a conv.
* ``pool``: windowed pooling and ROI pooling, a CUDA-core kernel of its own (TensorRT keeps
  pooling layers apart from the conv before them); pointwise consumers fuse into it.
* ``reduce``: global pooling is a reduction over H x W, as ReduceMean (a pointwise prologue
  fuses into it).
* ``resample``: Resize/Upsample/GridSample, a kernel of its own that reads a gather of its input.
* ``select``: NonMaxSuppression and NonZero: sort/compare kernels with data-dependent output
  sizes, priced at their upper bound (every candidate kept).
"""

from __future__ import annotations

import math

from orin_emu.ops.base import MS, Cost, NodeView, attr_str, need, numel, register

TENSOR_CORE_MIN_N = 8  # mma.m16n8k16: the smallest tensor-core tile is 8 columns wide
BILINEAR_FLOPS = 8.0  # 4 taps, a multiply-add each, per sampled value
INTERP_TAPS = {"nearest": 1, "linear": 2, "bilinear": 2, "cubic": 4, "bicubic": 4}
ROI_SAMPLES = 2  # assumption: RoiAlign's sampling_ratio 0 (adaptive) samples 2 x 2 per bin
NMS_IOU_FLOPS = 15.0  # intersection (4 min/max, 2 sub, 1 mul), union (2 mul, 2 add), 1 div, cmp


# ---- convolutions
def conv_cost(node: NodeView, x_at: int, w_at: int, b_at: int | None, compute=None) -> Cost:
    """Conv or ConvTranspose FLOPs and GEMM shape, with X, W and B at the given inputs."""
    x, w = need(node, node.inp(x_at), "X input"), need(node, node.inp(w_at), "W input")
    out = need(node, node.out(), "output")
    group = int(node.attrs.get("group", 1))
    ksize = math.prod(w.shape[2:])
    bias = numel(out) if b_at is not None and node.inp(b_at) is not None else 0
    if node.op_type == "ConvTranspose":  # each input pixel scatters into C_out/group x kernel
        cout_g = w.shape[1]
        macs = numel(x) * cout_g * ksize
        mnk = (numel(x) // x.shape[1], cout_g * ksize, w.shape[0] // group)
    else:
        cout_g = w.shape[0] // group
        macs = numel(out) * w.shape[1] * ksize
        mnk = (numel(out) // w.shape[0], cout_g, w.shape[1] * ksize)
    if group > 1 and cout_g < TENSOR_CORE_MIN_N:
        return Cost("stencil", 2.0 * macs + bias, compute)
    return Cost("conv", 2.0 * macs + bias, compute, mnk)


@register("Conv", "ConvTranspose")
def _conv(node: NodeView) -> Cost:
    return conv_cost(node, 0, 1, 2)


@register("ConvInteger")
def _conv_integer(node: NodeView) -> Cost:
    return conv_cost(node, 0, 1, None, "int8")


@register("QLinearConv", domains=("", MS))
def _qlinear_conv(node: NodeView) -> Cost:
    """x, x_scale, x_zp, w, w_scale, w_zp, y_scale, y_zp, B: INT8 math, requantized output."""
    cost = conv_cost(node, 0, 3, 8, "int8")
    return Cost(cost.kind, cost.flops + 2.0 * numel(node.out()), "int8", cost.gemm_mnk)


@register("DeformConv")
def _deform_conv(node: NodeView) -> Cost:
    """A conv whose im2col gathers each tap bilinearly at a learned offset."""
    cost = conv_cost(node, 0, 1, 3)
    x, w = node.inp(0), node.inp(1)
    taps = numel(node.out()) // w.shape[0] * x.shape[1] * math.prod(w.shape[2:])
    return Cost(cost.kind, cost.flops + BILINEAR_FLOPS * taps, None, cost.gemm_mnk)


ACTIVATION_FLOPS = {"": 0.0, "Relu": 1.0, "LeakyRelu": 2.0, "Tanh": 4.0, "Sigmoid": 4.0}


@register("FusedConv", domains=(MS,))
def _fused_conv(node: NodeView) -> Cost:
    """onnxruntime's Conv + activation (+ Z residual) in one kernel."""
    cost = conv_cost(node, 0, 1, 2)
    act = ACTIVATION_FLOPS.get(attr_str(node, "activation", ""), 4.0)
    extra = (act + (1.0 if node.inp(3) is not None else 0.0)) * numel(node.out())
    return Cost(cost.kind, cost.flops + extra, None, cost.gemm_mnk)


# ---- pooling
def _window(node: NodeView) -> int:
    return math.prod(int(k) for k in node.attrs["kernel_shape"])


@register("QLinearAveragePool", domains=(MS,))
@register("MaxPool", "AveragePool")
def _pool(node: NodeView) -> Cost:
    """One compare (max) or add (average) per window tap per output element."""
    return Cost("pool", float(_window(node) * numel(node.out())))


@register("LpPool")
def _lp_pool(node: NodeView) -> Cost:
    return Cost("pool", 2.0 * _window(node) * numel(node.out()))  # |x|^p and a sum per tap


@register("QLinearGlobalAveragePool", domains=(MS,))
@register("GlobalAveragePool", "GlobalMaxPool")
def _global_pool(node: NodeView) -> Cost:
    return Cost("reduce", float(numel(node.inp(0))))


@register("GlobalLpPool")
def _global_lp_pool(node: NodeView) -> Cost:
    return Cost("reduce", 2.0 * numel(node.inp(0)))


@register("RoiAlign")
def _roi_align(node: NodeView) -> Cost:
    """Per output bin: ratio^2 bilinear samples averaged; X is read only where sampled."""
    x, out = need(node, node.inp(0), "X input"), need(node, node.out(), "output")
    ratio = int(node.attrs.get("sampling_ratio", 0)) or ROI_SAMPLES
    samples = numel(out) * ratio * ratio
    reads = min(x.nbytes, samples * 4 * x.nbytes // max(numel(x), 1))
    return Cost("pool", (BILINEAR_FLOPS + 1.0) * samples, reads={0: reads})


@register("MaxRoiPool")
def _max_roi_pool(node: NodeView) -> Cost:
    """Upper bound: each ROI spans the whole map, one compare per input element per ROI."""
    x, rois = need(node, node.inp(0), "X input"), need(node, node.inp(1), "rois input")
    return Cost("pool", float(rois.shape[0] * numel(x) // x.shape[0]))


# ---- resampling
def _interp_flops(node: NodeView, mode: str) -> float:
    """Per output element: taps^d weighted taps (a multiply-add each) over the d resized axes."""
    x, out = need(node, node.inp(0), "X input"), need(node, node.out(), "output")
    resized = sum(a != b for a, b in zip(x.shape, out.shape, strict=False)) or 1
    taps = INTERP_TAPS.get(mode, 2)
    return (1.0 if taps == 1 else 2.0 * taps**resized) * numel(out)


@register("Resize", "Upsample")
def _resize(node: NodeView) -> Cost:
    return Cost("resample", _interp_flops(node, attr_str(node, "mode", "nearest")))


@register("GridSample", domains=("", MS))
def _grid_sample(node: NodeView) -> Cost:
    """Interpolation per output element plus the grid's unnormalisation (4 FLOPs a point)."""
    mode = attr_str(node, "mode", "linear")
    grid = need(node, node.inp(1), "grid input")
    taps = INTERP_TAPS.get(mode, 2)
    d = grid.shape[-1]  # 2-D or 3-D sampling
    per = 1.0 if taps == 1 else 2.0 * taps**d
    return Cost("resample", per * numel(node.out()) + 2.0 * numel(grid))


@register("AffineGrid")
def _affine_grid(node: NodeView) -> Cost:
    out = need(node, node.out(), "output")
    return Cost("elementwise", 2.0 * numel(out) * out.shape[-1])  # theta @ [x, y, 1] per point


# ---- detection post-processing
def nms_output_shape(boxes_shape: tuple[int, ...], attrs: dict) -> tuple[int, ...]:
    """Upper bound of NonMaxSuppression's [selected, 3]: every box kept."""
    return (boxes_shape[0] * boxes_shape[1], 3)


@register("NonMaxSuppression", output_shape=nms_output_shape)
def _nms(node: NodeView) -> Cost:
    """Per (batch, class): sort N scores, then IoU of every pair above the diagonal."""
    boxes, scores = need(node, node.inp(0), "boxes input"), need(node, node.inp(1), "scores")
    n = boxes.shape[1]
    lists = scores.shape[0] * scores.shape[1]
    sort = n * max(math.log2(n), 1.0)
    return Cost("select", lists * (sort + NMS_IOU_FLOPS * n * (n - 1) / 2))


def nonzero_output_shape(x_shape: tuple[int, ...], attrs: dict) -> tuple[int, ...]:
    """Upper bound of NonZero's [rank, count]: every element non-zero."""
    return (len(x_shape), math.prod(x_shape))


@register("NonZero", output_shape=nonzero_output_shape)
def _nonzero(node: NodeView) -> Cost:
    return Cost("select", 2.0 * numel(node.inp(0)))  # test + prefix sum per element
