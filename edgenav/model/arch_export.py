"""Weightless export of an architecture with the navigation action heads, cached by content.

``export_arch`` is what ``edgenav emulate --arch`` runs, and the way in for notebooks and
benchmarks. A warm cache is found without importing torch (``edgenav.export.options``).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from edgenav.arch.config import load_arch, to_dict
from edgenav.errors import EdgeNavError
from edgenav.export.options import ExportOptions, cached_manifest
from edgenav.paths import cache_dir, safe_name


def _action_heads(exit_layers: tuple[int, ...]):
    """Export hook: one exit head per exit layer (one shared graph) and the final head."""
    from edgenav.arch.llama import RMSNorm
    from edgenav.export.segments import Segment
    from edgenav.model.exits import ActionHead

    def segments(ctx) -> list[Segment]:
        d = ctx.text.hidden_size
        with ctx.device:
            head = ActionHead(d, RMSNorm(d, ctx.text.rms_norm_eps)).to(ctx.dtype)
            final = ActionHead(d, ctx.backbone.norm).to(ctx.dtype)
        example = {"last_hidden": ctx.tensor(1, d)}
        out = [
            Segment(
                f"exit_{layer}",
                "exit_head",
                head if i == 0 else None,
                dict(example),
                ("logits",),
                fields={"after_layer": layer},
                onnx="exit_head.onnx",
            )
            for i, layer in enumerate(exit_layers)
        ]
        return [*out, Segment("final", "final_head", final, dict(example), ("logits",))]

    return segments


def _check_exits(exit_layers: Sequence[int], cfg) -> tuple[int, ...]:
    depth = (getattr(cfg, "text", None) or cfg).num_hidden_layers
    exits = tuple(sorted({int(v) for v in exit_layers}))
    if exits and not (1 <= exits[0] and exits[-1] < depth):
        raise EdgeNavError(
            f"--exit-layers {list(exits)}: exit layers must be inside {cfg.name}'s depth "
            f"(1..{depth - 1})"
        )
    return exits


def export_arch(arch: str, exit_layers: Sequence[int] = ()) -> Path:
    """Weightless segment export of ``arch`` with action heads after ``exit_layers``; returns
    its manifest path (cached by content under ``$EDGENAV_CACHE/segments``, in a folder named
    by the config's ``name`` made safe and the content hash; a damaged one is rebuilt)."""
    cfg = load_arch(arch)
    exits = _check_exits(exit_layers, cfg)
    key = json.dumps(
        {"arch": to_dict(cfg), "exits": list(exits), "heads": "action/1"},
        sort_keys=True,
        default=str,
    )
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    out = cache_dir("segments") / f"{safe_name(cfg.name)}-{digest}"
    opts = ExportOptions(weightless=True, exit_layers=exits, cache_key=digest)
    cached = cached_manifest(cfg, out, opts, what="cached export ($EDGENAV_CACHE)")
    if cached is not None:
        return cached
    from edgenav.export.segments import export_segments  # torch: only when exporting

    return export_segments(cfg, out, replace(opts, extra_segments=_action_heads(exits)))
