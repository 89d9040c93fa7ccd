"""GPTQ 4-bit weight quantization (Frantar et al.; IST-DASLab/gptq), implemented here.

Per linear, with inputs X collected from the model whose earlier linears are already quantized:
H = (2/n) sum x x^T; dead columns (H_ii = 0) get H_ii = 1 and W[:, i] = 0; damping
0.01 * mean(diag H); U = upper Cholesky factor of H^-1; columns are walked in blocks of 128,
each column's rounding error e = (w_i - q_i) / U_ii is pushed onto the later columns through U.
Grid: asymmetric min-max (range includes 0) per row (group_size=-1) or per group of columns.
With act_order, columns are visited by descending diag(H); group parameters are then taken on the
original contiguous groups ("static groups") so the stored layout needs no group index and maps
directly onto ONNX MatMulNBits.

Storage: 4-bit codes packed two per byte (low nibble first, as MatMulNBits), fp16 scales and
4-bit zero points per (row, group). The forward dequantizes exactly those numbers.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F
from tqdm import tqdm

from edgenav.errors import EdgeNavError
from edgenav.quant.modules import replace_module, select_linears

BITS = 4
MAXQ = 2**BITS - 1


def pack_nibbles(codes: torch.Tensor) -> torch.Tensor:
    """uint8 codes in 0..15, [..., M] -> [..., ceil(M/2)], element 2j in the LOW nibble."""
    if codes.shape[-1] % 2:
        codes = F.pad(codes, (0, 1))
    codes = codes.to(torch.uint8)
    return codes[..., 0::2] | (codes[..., 1::2] << 4)


def unpack_nibbles(packed: torch.Tensor, m: int) -> torch.Tensor:
    """Inverse of pack_nibbles: [..., ceil(m/2)] -> uint8 [..., m]."""
    both = torch.stack([packed & 0xF, packed >> 4], dim=-1)
    return both.reshape(*packed.shape[:-1], -1)[..., :m]


def gptq_stored_bytes(n: int, k: int, group_size: int = 128) -> int:
    """Packed 4-bit codes + fp16 scale and 4-bit zero point per (row, group)."""
    groups = 1 if group_size == -1 else -(-k // group_size)
    return n * -(-k // 2) + n * groups * 2 + n * -(-groups // 2)


@dataclass(frozen=True)
class GPTQWeight:
    """A 4-bit weight: W[n, k] = scales[n, g] * (q[n, k] - zeros[n, g]), g = k // group."""

    qweight: torch.Tensor  # uint8 [N, ceil(K/2)]
    scales: torch.Tensor  # float16 [N, G]
    qzeros: torch.Tensor  # uint8 [N, ceil(G/2)]
    shape: tuple[int, int]
    group_size: int  # columns per group (K when quantized per row)
    scheme = "gptq4"

    @property
    def num_groups(self) -> int:
        return self.scales.shape[1]

    def codes(self) -> torch.Tensor:
        return unpack_nibbles(self.qweight, self.shape[1])

    def zeros(self) -> torch.Tensor:
        return unpack_nibbles(self.qzeros, self.num_groups)

    def dequantize(self) -> torch.Tensor:
        """Float32 [N, K]: the exact numbers GPTQLinear and MatMulNBits multiply by."""
        expand = lambda t: t.repeat_interleave(self.group_size, dim=1)[:, : self.shape[1]]  # noqa: E731
        q = self.codes().float()
        return expand(self.scales.float()) * (q - expand(self.zeros().float()))

    def stored_bytes(self) -> int:
        return gptq_stored_bytes(*self.shape, self.group_size)


def _grid(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Asymmetric min-max grid per row of `w` (range widened to include 0), fp16 scale."""
    lo = w.min(dim=1).values.clamp(max=0)
    hi = w.max(dim=1).values.clamp(min=0)
    flat = (lo == 0) & (hi == 0)
    lo, hi = torch.where(flat, -1.0, lo), torch.where(flat, 1.0, hi)
    scale = ((hi - lo) / MAXQ).half().float()
    scale = torch.where(scale == 0, torch.finfo(torch.float16).tiny, scale)
    zero = torch.round(-lo / scale).clamp(0, MAXQ)
    return scale, zero


def _quantize(w: torch.Tensor, scale: torch.Tensor, zero: torch.Tensor) -> torch.Tensor:
    return torch.clamp(torch.round(w / scale) + zero, 0, MAXQ)


def _group_params(w: torch.Tensor, group: int) -> tuple[torch.Tensor, torch.Tensor]:
    """[N, G] scales and zeros on contiguous column groups of `w`."""
    params = [_grid(w[:, g : g + group]) for g in range(0, w.shape[1], group)]
    return torch.stack([p[0] for p in params], 1), torch.stack([p[1] for p in params], 1)


def _pack(codes, scales, zeros, group) -> GPTQWeight:
    return GPTQWeight(
        qweight=pack_nibbles(codes.to(torch.uint8)),
        scales=scales.half(),
        qzeros=pack_nibbles(zeros.to(torch.uint8)),
        shape=tuple(codes.shape),
        group_size=group,
    )


def rtn_quantize(weight: torch.Tensor, group_size: int = 128) -> GPTQWeight:
    """Round-to-nearest on the same grid: the baseline GPTQ must beat."""
    w = weight.detach().float()
    group = w.shape[1] if group_size == -1 else group_size
    scales, zeros = _group_params(w, group)
    idx = torch.arange(w.shape[1]) // group
    codes = _quantize(w, scales[:, idx], zeros[:, idx])
    return _pack(codes, scales, zeros, group)


def gptq_quantize(
    weight: torch.Tensor,
    hessian: torch.Tensor,
    group_size: int = 128,
    act_order: bool = False,
    damp: float = 0.01,
    block: int = 128,
) -> GPTQWeight:
    """GPTQ one weight [N, K] given H = (2/n) sum x x^T [K, K] of its inputs."""
    w = weight.detach().float().clone()
    h = hessian.detach().double().clone()
    n_cols = w.shape[1]
    group = n_cols if group_size == -1 else group_size
    dead = torch.diag(h) == 0
    h[dead, dead] = 1
    w[:, dead] = 0
    scales, zeros = _group_params(w, group)  # static groups, original column order
    perm = torch.argsort(torch.diag(h), descending=True) if act_order else torch.arange(n_cols)
    w, h = w[:, perm], h[perm][:, perm]
    h += damp * torch.mean(torch.diag(h)) * torch.eye(n_cols, dtype=h.dtype)
    u = torch.linalg.cholesky(torch.cholesky_inverse(torch.linalg.cholesky(h)), upper=True).float()
    gidx = perm // group  # group of each visited column
    codes = torch.zeros_like(w)
    for i1 in range(0, n_cols, block):
        i2 = min(i1 + block, n_cols)
        w1, u1 = w[:, i1:i2].clone(), u[i1:i2, i1:i2]
        err = torch.zeros_like(w1)
        for i in range(i2 - i1):
            g = gidx[i1 + i]
            q = _quantize(w1[:, i], scales[:, g], zeros[:, g])
            codes[:, i1 + i] = q
            e = (w1[:, i] - scales[:, g] * (q - zeros[:, g])) / u1[i, i]
            w1[:, i:] -= e[:, None] * u1[i, i:][None, :]
            err[:, i] = e
        w[:, i2:] -= err @ u[i1:i2, i2:]
    codes = codes[:, torch.argsort(perm)]
    return _pack(codes, scales, zeros, group)


class GPTQLinear(nn.Module):
    """Linear layer holding a packed 4-bit weight; forward = x @ dequant(W)^T + b (exact)."""

    def __init__(self, qw: GPTQWeight, bias: torch.Tensor | None = None):
        super().__init__()
        self.out_features, self.in_features = qw.shape
        self.group_size = qw.group_size
        self.register_buffer("qweight", qw.qweight)
        self.register_buffer("scales", qw.scales)
        self.register_buffer("qzeros", qw.qzeros)
        self.register_buffer("bias", None if bias is None else bias.detach().float().clone())

    @classmethod
    def empty(cls, out_features: int, in_features: int, group_size: int, bias: bool):
        """Right-shaped zero buffers, to load a checkpoint into."""
        groups = -(-in_features // group_size)
        qw = GPTQWeight(
            torch.zeros(out_features, -(-in_features // 2), dtype=torch.uint8),
            torch.zeros(out_features, groups, dtype=torch.float16),
            torch.zeros(out_features, -(-groups // 2), dtype=torch.uint8),
            (out_features, in_features),
            group_size,
        )
        return cls(qw, torch.zeros(out_features) if bias else None)

    @property
    def quantized(self) -> GPTQWeight:
        return GPTQWeight(
            self.qweight, self.scales, self.qzeros,
            (self.out_features, self.in_features), self.group_size,
        )  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.quantized.dequantize().to(x.dtype)
        return F.linear(x, w, None if self.bias is None else self.bias.to(x.dtype))

    def extra_repr(self) -> str:
        return f"in={self.in_features}, out={self.out_features}, group={self.group_size}, 4-bit"


class _Stop(Exception):
    """Raised by a capture hook to cut a calibration forward short."""


class _HessianCapture:
    """Accumulates H for the next group of pending linears: the first one a forward calls and
    those fed the very same input tensor (q/k/v, gate/up). Any other linear cuts it short."""

    def __init__(self, pending: list[tuple[str, nn.Module]]):
        self.hess: dict[str, torch.Tensor] = {}
        self.count: dict[str, int] = {}
        self.input = None
        self.handles = [m.register_forward_pre_hook(self._hook(n)) for n, m in pending]

    def _hook(self, name: str):
        def fn(_mod, args):
            x = args[0]
            if self.input is None:
                self.input = x
            elif x is not self.input:
                raise _Stop
            x2 = x.detach().reshape(-1, x.shape[-1]).double()
            n_old, n_new = self.count.get(name, 0), x2.shape[0]
            h = self.hess.get(name, 0.0)
            self.hess[name] = h * (n_old / (n_old + n_new)) + (2 / (n_old + n_new)) * x2.T @ x2
            self.count[name] = n_old + n_new

        return fn

    def run(self, model, batches, forward) -> dict[str, torch.Tensor]:
        try:
            for batch in batches:
                self.input = None
                try:
                    with torch.no_grad():
                        forward(model, batch)
                except _Stop:
                    pass
        finally:
            for h in self.handles:
                h.remove()
        return self.hess


def gptq_quantize_model(
    model: nn.Module,
    calib_batches: Iterable,
    group_size: int = 128,
    act_order: bool = False,
    targets: Iterable[str] | None = None,
    skip: Iterable[str] = (),
    damp: float = 0.01,
    forward=None,
    method: str = "gptq",
) -> nn.Module:
    """Quantize the selected nn.Linear modules of `model` to 4 bits in place, in execution order.

    Each step runs the calibration batches through the model (earlier linears already
    quantized), stopping as soon as the next linear and those sharing its input (q/k/v,
    gate/up) have seen their inputs, then GPTQs that group. `forward(model, batch)` defaults to
    `model(batch)`. method="rtn" gives the round-to-nearest baseline (no data needed).
    """
    if group_size != -1 and group_size <= 0:
        raise EdgeNavError(f"gptq_quantize_model: group_size must be -1 or > 0, got {group_size}")
    if method not in ("gptq", "rtn"):
        raise EdgeNavError(f"gptq_quantize_model: method must be 'gptq' or 'rtn', got {method!r}")
    pending = select_linears(model, targets, skip)
    if not pending:
        raise EdgeNavError(f"gptq_quantize_model: no nn.Linear matches targets={targets}")
    if method == "rtn":
        for name, lin in pending:
            replace_module(model, name, GPTQLinear(rtn_quantize(lin.weight, group_size), lin.bias))
        return model
    batches = list(calib_batches)
    if not batches:
        raise EdgeNavError("gptq_quantize_model: no calibration batches")
    forward = forward or (lambda m, b: m(b))
    bar = tqdm(total=len(pending), desc="gptq", disable=None)
    while pending:
        hess = _HessianCapture(pending).run(model, batches, forward)
        if not hess:
            left = [n for n, _ in pending][:3]
            raise EdgeNavError(f"gptq_quantize_model: linears {left} never ran on the batches")
        mods = dict(pending)
        for name, h in hess.items():
            lin = mods[name]
            qw = gptq_quantize(lin.weight, h, group_size, act_order, damp)
            replace_module(model, name, GPTQLinear(qw, lin.bias))
        pending = [(n, m) for n, m in pending if n not in hess]
        bar.update(len(hess))
    bar.close()
    return model
