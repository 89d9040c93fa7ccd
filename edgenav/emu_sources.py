"""edgenav's model sources for orin_emu's budget tests (``orin_emu.sources``): ``arch=`` (a
built-in architecture name or an HF config.json, exported weightless with the action heads
``exit_layers`` asks for) and ``variant=`` (one of the seven variants, exported as ``edgenav
export --variant`` does, at ``scale=`` openvla-7b unless given). Loaded through the entry point
``orin_emu.model_sources: edgenav``; orin_emu never imports edgenav.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from edgenav.errors import EdgeNavError
from orin_emu.atomic import atomic_dir
from orin_emu.errors import EmuError
from orin_emu.sources import SOURCES, ModelSource, Resolved, in_base

DEFAULT_SCALE = "openvla-7b"  # the paper's target model


def _arch(value, extra: dict, options: dict, base: Path) -> Resolved:
    from edgenav.model.arch_export import export_arch

    if not isinstance(value, str | Path):
        raise EmuError(f"arch={value!r}: give a built-in name or a config.json path")
    local = in_base(value, base)
    name = local if str(value).endswith(".json") or local.exists() else value
    try:
        manifest = export_arch(name, tuple(options.get("exit_layers", ())))
    except EdgeNavError as err:
        raise EmuError(f"arch={str(value)!r}: {err}") from None
    return Resolved(manifest, str(value))


def variant_export(variant: str, scale: str) -> Path:
    """The variant's export (``edgenav export --variant``), cached under
    ``$EDGENAV_CACHE/variants`` by what decides its graphs; built in a temp folder and renamed
    into place, so a killed export is never found half-written."""
    from edgenav.model.exit_mix import measured_exit_mix
    from edgenav.model.variant_table import EXIT_LAYERS, get_variant
    from edgenav.paths import cache_dir
    from edgenav.profile.pricing import export_code_hash

    get_variant(variant)  # a one-line error for an unknown name
    mix = measured_exit_mix(variant, EXIT_LAYERS)  # the export's default depth is part of it
    tag = hashlib.sha256(repr(mix).encode()).hexdigest()[:8]
    out = cache_dir("variants") / f"{scale}-{variant}-{export_code_hash()}-{tag}"
    if (out / "manifest.json").is_file():
        return out
    from edgenav.model.export import export_variant

    with atomic_dir(out, "manifest.json") as tmp:
        export_variant(variant, scale, tmp)
    return out


def _variant(value, extra: dict, options: dict, base: Path) -> Resolved:
    from edgenav.model.export import SCALES
    from edgenav.model.variant_table import VARIANTS

    scale = extra.get("scale", DEFAULT_SCALE)
    if value not in VARIANTS:
        raise EmuError(f"variant={value!r}: unknown; allowed: {', '.join(VARIANTS)}")
    if scale not in SCALES:
        raise EmuError(f"scale={scale!r}: unknown; allowed: {', '.join(SCALES)}")
    return Resolved(variant_export(value, scale), f"{value} ({scale})")


SOURCES.register(ModelSource("arch", "built-in architecture name or HF config.json", _arch))
SOURCES.register(
    ModelSource(
        "variant",
        "an EdgeNav variant, exported at scale= (default openvla-7b)",
        _variant,
        extra=("scale",),
    )  # fmt: skip
)
