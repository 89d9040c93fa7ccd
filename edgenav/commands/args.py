"""Argument types the commands share: comma-separated lists and seeds (one rule each)."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from orin_emu.errors import EmuError
from orin_emu.workload import check_seed


def comma_list(cast: Callable, what: str) -> Callable[[str], tuple]:
    """An argparse type for comma-separated values, e.g. ``6,12,18``; an empty item (``1,,2``,
    a trailing comma, only commas) is an error, not something to drop silently."""

    def parse(text: str) -> tuple:
        items = [x.strip() for x in text.split(",")]
        if not all(items):
            raise argparse.ArgumentTypeError(f"{text!r} has an empty item; expected {what}")
        try:
            return tuple(cast(x) for x in items)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated {what}, got {text!r}"
            ) from None

    return parse


def seed(text: str) -> int:
    """An argparse type for ``--seed``: ``orin_emu.workload.check_seed``'s rule."""
    try:
        return check_seed(int(text))
    except (ValueError, EmuError):
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer in 0..2**63-1") from None
