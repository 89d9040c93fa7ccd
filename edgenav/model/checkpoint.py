"""Checkpoints as safetensors (no pickle code runs on load); ``.pt`` only via weights_only=True."""

from __future__ import annotations

from collections.abc import Callable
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


def load_checkpoint(model: nn.Module, path: str | Path) -> nn.Module:
    """Load weights that match the model exactly: every key present with the same shape."""
    return load_state(model, read_state(path), str(path))


def load_state(
    model: nn.Module,
    state: dict[str, torch.Tensor],
    where: str,
    subset: Callable[[str], bool] | None = None,
) -> nn.Module:
    """Load ``state`` into the model's keys (those ``subset`` picks); any mismatch is an error."""
    expected = {k: v for k, v in model.state_dict().items() if subset is None or subset(k)}
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing:
        raise EdgeNavError(f"checkpoint {where} lacks {len(missing)} key(s), first {missing[0]!r}")
    if unexpected:
        raise EdgeNavError(
            f"checkpoint {where} has {len(unexpected)} key(s) the config does not, "
            f"first {unexpected[0]!r}"
        )
    for key, value in state.items():
        if value.shape != expected[key].shape:
            raise EdgeNavError(
                f"checkpoint {where}: {key!r} has shape {list(value.shape)}, "
                f"the config needs {list(expected[key].shape)}"
            )
    model.load_state_dict(state, strict=subset is None)
    return model
