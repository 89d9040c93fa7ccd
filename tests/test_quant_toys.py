"""Small Llama-shaped models and ONNX helpers shared by the quant tests (plus their own check)."""

import functools
import warnings

import numpy as np
import onnx
import torch
from torch import nn

from edgenav.quant.onnx_ops import cpu_session


class ToyBlock(nn.Module):
    """HF-named linears (q/k/v/o, gate/up/down, one biased) in a cheap residual block + head."""

    def __init__(self, d: int = 128, ff: int = 384):
        super().__init__()
        for name in ("q_proj", "k_proj", "v_proj", "o_proj"):
            setattr(self, name, nn.Linear(d, d, bias=name == "q_proj"))
        self.gate_proj, self.up_proj = nn.Linear(d, ff, bias=False), nn.Linear(d, ff, bias=False)
        self.down_proj = nn.Linear(ff, d, bias=False)
        self.head = nn.Linear(d, 4)

    def forward(self, x):
        x = x + self.o_proj(self.v_proj(x) * torch.sigmoid(self.q_proj(x) + self.k_proj(x)))
        x = x + self.down_proj(nn.functional.silu(self.gate_proj(x)) * self.up_proj(x))
        return self.head(x)


def toy(seed: int = 0, device: str = "cpu") -> ToyBlock:
    torch.manual_seed(seed)
    return ToyBlock().to(device).eval()


def inputs(*shape, seed: int = 1) -> torch.Tensor:
    """Correlated, channel-scaled activations (like real hidden states, unlike iid noise); one
    fixed distribution, `seed` draws the samples."""
    g = torch.Generator().manual_seed(1234)
    mix = torch.randn(shape[-1], shape[-1], generator=g) / shape[-1] ** 0.5
    scale = torch.exp(0.7 * torch.randn(shape[-1], generator=g))
    g.manual_seed(seed)
    return (torch.randn(*shape, generator=g) @ mix) * scale


def export(model: nn.Module, x: torch.Tensor, optimize: bool = False) -> onnx.ModelProto:
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        return torch.onnx.export(model, (x,), dynamo=True, optimize=optimize).model_proto


@functools.cache
def _float_graph(shape: tuple[int, ...]) -> bytes:
    return export(toy(), torch.zeros(shape)).SerializeToString()


def toy_graph(*shape: int) -> onnx.ModelProto:
    """The float toy's exported graph (cached per input shape). Quantizing every linear replaces
    all its weights, so it stands for `export(dequantized_copy(q))` of any quantized toy `q`."""
    return onnx.ModelProto.FromString(_float_graph(shape))


def run_ort(model: onnx.ModelProto, feeds: dict) -> np.ndarray:
    return cpu_session(model).run(None, feeds)[0]


def op_types(model: onnx.ModelProto) -> list[str]:
    return [n.op_type for n in model.graph.node]


def rel_err(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / np.abs(b).max())


def test_toy_float_export_matches_torch():
    model, x = toy(), inputs(2, 5, 128)
    with torch.no_grad():
        assert rel_err(run_ort(toy_graph(2, 5, 128), {"x": x.numpy()}), model(x).numpy()) < 1e-5
