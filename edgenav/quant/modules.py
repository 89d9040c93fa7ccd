"""Module surgery shared by every quantizer and by LoRA: pick the linears, swap a module in."""

from __future__ import annotations

from collections.abc import Iterable

from torch import nn


def select_linears(
    model: nn.Module, targets: Iterable[str] | None = None, skip: Iterable[str] = ()
) -> list[tuple[str, nn.Linear]]:
    """(qualified name, module) of every plain nn.Linear to quantize.

    `targets`: leaf names (e.g. "q_proj") or qualified names to include, None = all linears;
    `skip`: leaf names or qualified-name prefixes to leave in float (heads, exit MLPs).
    """
    targets = None if targets is None else set(targets)
    skip = tuple(skip)
    chosen = []
    for name, mod in model.named_modules():
        if type(mod) is not nn.Linear:
            continue
        leaf = name.rsplit(".", 1)[-1]
        if targets is not None and leaf not in targets and name not in targets:
            continue
        if leaf in skip or any(name == s or name.startswith(s + ".") for s in skip):
            continue
        chosen.append((name, mod))
    return chosen


def replace_module(model: nn.Module, name: str, new: nn.Module) -> None:
    """Put `new` at qualified `name` inside `model`, in the train/eval mode of the old one."""
    parent_name, _, leaf = name.rpartition(".")
    parent = model.get_submodule(parent_name) if parent_name else model
    new.train(getattr(parent, leaf).training)
    setattr(parent, leaf, new)
