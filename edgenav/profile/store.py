"""The results folder ``results/<run-id>/``: unit results, tables, figures, the report.

Unit results live in ``units/<key>.pkl``, each written atomically (temp file + rename), so a
run killed at any moment leaves only whole units. ``--resume`` keeps them and runs only what is
missing; a run without it starts the folder's units afresh. The folder's ``config.json``
names what the run computes: resuming with other settings is a one-line error, not a mix.
"""

from __future__ import annotations

import io
import json
import pickle
import shutil
from pathlib import Path

import pandas as pd

from edgenav.errors import EdgeNavError
from orin_emu.atomic import atomic_path, atomic_write


class RunStore:
    def __init__(self, root: str | Path, config: dict, resume: bool = False):
        self.root = Path(root)
        self.units = self.root / "units"
        config_path = self.root / "config.json"
        text = json.dumps(config, indent=2, sort_keys=True, default=str) + "\n"
        if resume and config_path.is_file() and config_path.read_text() != text:
            raise EdgeNavError(f"{self.root}: --resume with other settings than that run's")
        if not resume and self.units.exists():
            shutil.rmtree(self.units)
        self.units.mkdir(parents=True, exist_ok=True)
        atomic_write(config_path, text)

    def _unit(self, key: str) -> Path:
        return self.units / f"{key}.pkl"

    def has(self, key: str) -> bool:
        return self._unit(key).is_file()

    def save(self, key: str, result) -> None:
        atomic_write(self._unit(key), pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL))

    def load(self, key: str):
        try:
            return pickle.loads(self._unit(key).read_bytes())
        except (OSError, pickle.UnpicklingError, EOFError) as err:
            raise EdgeNavError(f"{self._unit(key)}: unreadable unit result ({err})") from None

    def write_parquet(self, name: str, frame: pd.DataFrame) -> Path:
        with atomic_path(self.root / name, suffix=".parquet") as tmp:
            frame.to_parquet(tmp, index=False)
        return self.root / name

    def write_csv(self, name: str, frame: pd.DataFrame) -> Path:
        buf = io.StringIO()
        frame.to_csv(buf, index=False)
        return atomic_write(self.root / name, buf.getvalue())

    def write_json(self, name: str, obj) -> Path:
        text = json.dumps(obj, indent=2, sort_keys=True, default=_plain) + "\n"
        return atomic_write(self.root / name, text)

    def write_text(self, name: str, text: str | bytes) -> Path:
        return atomic_write(self.root / name, text)


def _plain(x):
    """numpy scalars and arrays in JSON."""
    return x.tolist() if hasattr(x, "tolist") else str(x)
