"""Which parts of a model are stored in which weight format, as one value.

A ``PrecisionMap`` names a format per segment role (``orin_emu.manifest.ROLES``: vision towers +
projectors, embeddings, decoder linears, heads). An exporter writes it into manifest.json as
each segment's ``precision`` (``apply``) and the emulator applies the same map to graphs that
carry none, so a variant priced from an architecture and from its export stores every part
in the same format (a uniform ``--precision`` once quantized the vision towers of one route
only). ``parts`` says, per part, the format a model is priced in.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from orin_emu.errors import EmuError
from orin_emu.formats import get_format
from orin_emu.manifest import ROLES

if TYPE_CHECKING:
    from orin_emu.manifest import Manifest


@dataclass(frozen=True)
class PrecisionMap:
    """Format name per role; roles not named are stored in ``default``."""

    formats: tuple[tuple[str, str], ...]
    default: str = "fp16"

    def __post_init__(self) -> None:
        for role, fmt in (*self.formats, ("default", self.default)):
            if role != "default" and role not in ROLES:
                raise EmuError(f"precision map: role {role!r} is not one of {', '.join(ROLES)}")
            get_format(fmt)  # unknown format: EmuError naming the allowed ones
        object.__setattr__(self, "formats", tuple(sorted(dict(self.formats).items())))

    @classmethod
    def quantized(cls, fmt: str, roles: tuple[str, ...] = ("decoder",)) -> PrecisionMap:
        """``roles`` in ``fmt``, the rest FP16 (QLoRA/GPTQ/INT8 recipes quantize the decoder
        linears and keep vision, embeddings and heads in high precision)."""
        return cls(tuple((r, get_format(fmt).name) for r in roles))

    def for_role(self, role: str) -> str:
        return dict(self.formats).get(role, self.default)

    def apply(self, manifest: Manifest) -> Manifest:
        """``manifest`` with every segment's ``precision`` (and the model's: the decoder's)
        set from this map."""
        segments = tuple(replace(s, precision=self.for_role(s.role)) for s in manifest.segments)
        return replace(manifest, segments=segments, precision=self.for_role("decoder"))

    def to_json(self) -> dict[str, str]:
        return dict(self.formats) | {"default": self.default}


def parts(formats: dict[str, str | None], roles: dict[str, str]) -> dict[str, str]:
    """Part description -> format, from per-segment formats and each segment's role (a part
    whose segments differ lists each format; None: priced as the graph stores it)."""
    out: dict[str, list[str]] = {}
    for name, fmt in formats.items():
        label = out.setdefault(ROLES[roles[name]], [])
        if (fmt or "as stored") not in label:
            label.append(fmt or "as stored")
    return {part: "/".join(fmts) for part, fmts in out.items()}
