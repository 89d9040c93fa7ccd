"""Float checkpoints: load weights that match the model exactly (file IO: ``weights_io``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from edgenav.errors import EdgeNavError
from edgenav.weights_io import read_state, save_checkpoint

__all__ = ["load_checkpoint", "load_state", "read_state", "save_checkpoint"]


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
