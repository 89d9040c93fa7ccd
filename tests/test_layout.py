"""Project-wide invariants: orin_emu stands alone, and the emulator ships what a clone needs."""

import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import orin_emu

ROOT = Path(__file__).resolve().parents[1]


def test_orin_emu_never_imports_edgenav():
    modules = [f"orin_emu.{m.name}" for m in pkgutil.iter_modules(orin_emu.__path__)]
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        "print(sorted(n for n in sys.modules if n.split('.')[0] == 'edgenav'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_calibration_set_ships_inside_the_package():
    data = json.loads((ROOT / "orin_emu" / "data" / "orin-calibration.json").read_text())
    points = data["microbenchmarks"] + data["end_to_end"] + data["power"]
    assert len(points) >= 12 and all("source" in p for p in points)
