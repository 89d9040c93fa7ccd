"""Where a budget test's model comes from: one registry of model sources, so orin_emu can take
names it does not know (an architecture, a variant) without importing the package that does.

Each source is a keyword (``model=``, ``arch=``, ``variant=``) with a resolver that turns its
value into something ``SegmentedModel.load`` reads plus the emulator options it implies.
orin_emu registers ``model`` (a segment folder, manifest.json or .onnx file); other packages
register theirs in a module named by an entry point of the group ``orin_emu.model_sources``
(edgenav: ``edgenav.emu_sources``), loaded the first time a keyword is not yet known.
Relative paths resolve against ``base``: the test file's folder, or the budgets file's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from orin_emu.errors import EmuError
from orin_emu.registry import Registry

ENTRY_POINTS = "orin_emu.model_sources"


@dataclass(frozen=True)
class Resolved:
    """A model ready to emulate: ``model`` (path or SegmentedModel), a label for messages, and
    emulator options the source implies (a user's own options win)."""

    model: Any
    label: str
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ModelSource:
    name: str  # the keyword that names the model
    help: str
    resolve: Callable[[Any, dict, dict, Path], Resolved]  # value, its extras, options, base
    extra: tuple[str, ...] = ()  # further keywords it reads (variant: scale)


SOURCES: Registry[ModelSource] = Registry("model source")
_loaded = False


def load_plugins() -> None:
    """Import every registered ``orin_emu.model_sources`` module once (they register here)."""
    global _loaded
    if not _loaded:
        _loaded = True
        for ep in entry_points(group=ENTRY_POINTS):
            ep.load()


def in_base(value: str | Path, base: Path) -> Path:
    """``value`` as a path, relative ones taken from ``base``."""
    path = Path(value).expanduser()
    return path if path.is_absolute() else base / path


def _model_path(value, extra: dict, options: dict, base: Path) -> Resolved:
    if not isinstance(value, str | Path):
        return Resolved(value, getattr(getattr(value, "manifest", None), "model", "model"))
    path = in_base(value, base)
    if not path.exists():
        raise EmuError(f"model={str(value)!r}: {path} does not exist")
    return Resolved(path, str(value))


SOURCES.register(
    ModelSource(
        "model", "segment folder, manifest.json or .onnx file (or a SegmentedModel)", _model_path
    )  # fmt: skip
)


def keywords() -> tuple[str, ...]:
    """Every keyword some source reads (source names first)."""
    load_plugins()
    return (*SOURCES.names(), *(k for s in SOURCES for k in s.extra))


def resolve(given: dict, base: Path) -> tuple[Resolved, dict]:
    """Pop the model's keywords out of ``given``: (the resolved model, the remaining options)."""
    load_plugins()
    named = [s for s in SOURCES if s.name in given]
    if len(named) != 1:
        what = " or ".join(f"{s.name}=" for s in SOURCES)
        got = ", ".join(s.name for s in named) or "none"
        raise EmuError(f"give the model as exactly one of {what} (got {got})")
    source = named[0]
    rest = dict(given)
    value = rest.pop(source.name)
    extra = {k: rest.pop(k) for k in source.extra if k in rest}
    stray = [k for s in SOURCES if s is not source for k in s.extra if k in rest]
    if stray:
        raise EmuError(f"{', '.join(stray)}= does not go with {source.name}=")
    return source.resolve(value, extra, rest, base), rest
