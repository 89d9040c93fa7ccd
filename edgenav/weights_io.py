"""Weights on disk as safetensors (no pickle code runs on load); ``.pt`` only via weights_only.

The bottom layer of checkpoint IO: ``edgenav.model.checkpoint`` (float models) and
``edgenav.quant.checkpoint`` (quantized models) both build on it, neither on the other.
"""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from edgenav.errors import EdgeNavError
from orin_emu.atomic import atomic_path


def save_checkpoint(model: nn.Module, path: str | Path, metadata: dict[str, str] | None = None):
    """Write the state dict atomically (temp file + os.replace): a crash leaves the old file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(state, tmp, metadata=metadata)
    return path


def read_state(path: str | Path) -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.is_file():
        raise EdgeNavError(f"checkpoint {path} does not exist")
    try:
        if path.suffix in (".pt", ".pth", ".bin"):
            return torch.load(path, map_location="cpu", weights_only=True)
        return load_file(path)
    except (SafetensorError, RuntimeError, OSError, ValueError) as err:
        raise EdgeNavError(f"checkpoint {path} is not a readable weights file: {err}") from None
