"""The default depth of an exported early-exit variant: the trained agent's own exit mix.

Calibration (``edgenav.train.calibrate.measure_exit_mix``) measures, per variant with an exit
policy, how often a val step leaves at each exit head, and stores it in the checkpoint's
lam.json. Exports carry it into manifest.json (``orin_emu.manifest.ExitMix``), so nav-step
prices them where the agent leaves unless the caller gives --exit-probs or a depth trace. Reads
JSON only: ``edgenav emulate --arch --variant`` with a warm cache imports no torch.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from edgenav.errors import EdgeNavError
from edgenav.paths import SHIPPED_LAM
from orin_emu.manifest import ExitMix


def measured_exit_mix(
    variant: str, exit_layers: tuple[int, ...], root: Path = SHIPPED_LAM
) -> ExitMix | None:
    """``variant``'s measured exit mix from the checkpoint at ``root`` (default the shipped
    LAM), where the export has the checkpoint's exits; None for a full-depth variant, other
    exits, or a checkpoint that predates the measurement."""
    path = root / "lam.json"
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise EdgeNavError(f"{path}: unreadable ({err})") from None
    if tuple(meta.get("exit_layers", ())) != tuple(exit_layers):
        return None
    entry = meta.get("exit_mix", {}).get(variant)
    mix = ExitMix.parse(entry, tuple(exit_layers), f"{path}: exit_mix.{variant}")
    where = "shipped LAM" if root == SHIPPED_LAM else str(root)
    return None if mix is None else replace(mix, source=f"{where}: {mix.source}")
