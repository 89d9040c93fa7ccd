"""Where edgenav keeps what it can rebuild (weightless exports, default datasets)."""

import os
from pathlib import Path


def cache_root() -> Path:
    """``$EDGENAV_CACHE``, else ``~/.cache/edgenav``: everything in it can be deleted."""
    return Path(os.environ.get("EDGENAV_CACHE") or Path.home() / ".cache" / "edgenav")
