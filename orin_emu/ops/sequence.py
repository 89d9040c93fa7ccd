"""Sequence and signal operators: recurrent cells and spectral transforms.

Recurrent cells (LSTM, GRU, RNN) are ``gemm`` kernels: every timestep multiplies the batch's
[x_t, h_{t-1}] by the gate weights, a skinny GEMM of (M, N, K) = (batch, gates x hidden,
input + hidden) repeated T x directions times (the pricer recovers that count from the FLOPs,
as it recovers a batched matmul's), plus the gate nonlinearities per hidden unit. cuDNN and
TensorRT run a sequence as one persistent kernel, so it is one launch; the weights W are
re-priced like any GEMM weight (the recurrent R stays as stored).

DFT/STFT are ``fft`` kernels of their own: 5 N log2 N FLOPs per complex transform of length N
(the radix-2 Cooley-Tukey count) on the CUDA cores.
"""

from __future__ import annotations

import math

from orin_emu.ops.base import Cost, NodeView, need, numel, register

# gates, and FLOPs per hidden unit per step outside the GEMM (bias adds, sigmoid/tanh ~4 each,
# the cell/state update)
CELLS = {"LSTM": (4, 8 + 3 * 4 + 2 * 4 + 4), "GRU": (3, 6 + 2 * 4 + 4 + 5), "RNN": (1, 2 + 4)}
FFT_FLOPS = 5.0  # per point per log2 N, radix-2 Cooley-Tukey


@register("LSTM", "GRU", "RNN")
def _recurrent(node: NodeView) -> Cost:
    x = need(node, node.inp(0), "X input")
    w = need(node, node.inp(1), "W input")  # [directions, gates * hidden, input]
    gates, pointwise = CELLS[node.op_type]
    dirs, hidden = w.shape[0], w.shape[1] // gates
    layout = int(node.attrs.get("layout", 0))
    steps, batch = (x.shape[1], x.shape[0]) if layout else (x.shape[0], x.shape[1])
    k = x.shape[-1] + hidden
    per_step = batch * (2.0 * gates * hidden * k + pointwise * hidden)
    return Cost("gemm", per_step * steps * dirs, None, (batch, gates * hidden, k))


def _fft(points: int, transforms: int) -> float:
    return FFT_FLOPS * points * max(math.log2(max(points, 2)), 1.0) * transforms


@register("DFT")
def _dft(node: NodeView) -> Cost:
    """The transformed axis' length is the output's along ``axis`` (default 1 of [B, N, 1|2])."""
    out = need(node, node.out(), "output")
    axis = int(node.attrs.get("axis", 1))
    n = out.shape[axis]
    return Cost("fft", _fft(n, numel(out) // out.shape[-1] // n))


@register("STFT")
def _stft(node: NodeView) -> Cost:
    """Output [B, frames, bins, 2]: one transform per frame (of the window's length, else of
    the onesided bins' 2 (bins - 1)), plus the windowing multiply."""
    out, window = need(node, node.out(), "output"), node.inp(2)
    n = window.shape[0] if window is not None else 2 * (out.shape[2] - 1)
    frames = out.shape[0] * out.shape[1]
    return Cost("fft", _fft(n, frames) + 1.0 * n * frames)
