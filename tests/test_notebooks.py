"""The tour notebooks run top to bottom on small parameters and compute sane figures.

Each notebook is executed with nbclient in a fresh kernel on *this* interpreter: a kernelspec
written into a temporary JUPYTER_PATH points at sys.executable, so a kernelspec elsewhere (a
user's ~/.local/share/jupyter, another python on PATH) cannot run it with other packages. The
parameter cell (tagged "parameters") is replaced by small values; the last cell prints one JSON
line that the assertions read.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import nbformat
import pytest
from ipykernel.kernelspec import get_kernel_dict
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
KERNEL = "edgenav-notebook-test"
EMULATOR_PARAMS = """
ARCH = "nano"  # 32-layer VLA of a few MB: exits, vision tower and heads, exported in seconds
STEPS = 300
PROFILE = "jetson-agx-orin-64gb"
EXIT_LAYERS = (6, 12, 18)
EXIT_PROBS = (0.3, 0.1, 0.05)
LOW_POWER_MODE = "30W"
CPU_LOAD = 0.7
HOT_AMBIENT_C = 80.0  # nano draws ~13 W: only a very hot enclosure reaches the trip point
HOT_SIM_S = 900.0
SEED = 0
"""
OBJECTNAV_PARAMS = """
SEED = 0
EPISODES_PER_SCENE = 3
DATA_DIR = "objectnav_data"
"""


@pytest.fixture
def run_notebook(tmp_path, monkeypatch):
    """Execute a notebook with its parameter cell replaced; returns (notebook, last JSON)."""
    spec = tmp_path / "jupyter" / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps(get_kernel_dict()))  # argv[0]: sys.executable
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    monkeypatch.setenv("EDGENAV_CACHE", str(tmp_path / "edgenav-cache"))
    monkeypatch.setenv("ORIN_EMU_CACHE", str(tmp_path / "orin-emu-cache"))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    work = tmp_path / "work"
    work.mkdir()

    def run(name: str, params: str):
        nb = nbformat.read(NOTEBOOKS / name, as_version=4)
        tagged = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
        assert len(tagged) == 1, f"{name}: expected one cell tagged 'parameters'"
        tagged[0].source = params.strip()
        client = NotebookClient(
            nb, kernel_name=KERNEL, timeout=120, resources={"metadata": {"path": str(work)}}
        )
        client.execute()  # raises CellExecutionError with the cell's traceback on any error
        streams = [o for o in nb.cells[-1].outputs if o.output_type == "stream"]
        summary = json.loads(streams[-1].text.strip().splitlines()[-1])
        assert os.path.samefile(summary["python"], sys.executable)
        return nb, summary, work

    return run


def _figures(nb) -> int:
    return sum(
        "image/png" in o.get("data", {})
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.outputs
    )


def test_emulator_tour(run_notebook):
    nb, s, _ = run_notebook("emulator_tour.ipynb", EMULATOR_PARAMS)
    assert s["model"] == "nano" and s["workload"] == "nav-step"
    assert s["peak_gb"]["nf4"] < s["peak_gb"]["fp16"]
    mean = s["mean_ms"]
    for precision in ("fp16", "nf4"):  # exits skip layers: shorter average step
        assert mean[f"{precision} exits MAXN 0.0 bnb"] < mean[f"{precision} full MAXN 0.0 bnb"]
    assert mean["nf4 exits 30W 0.0 bnb"] > mean["nf4 exits MAXN 0.0 bnb"]
    assert mean["nf4 exits MAXN 0.7 bnb"] > mean["nf4 exits MAXN 0.0 bnb"]
    hot = s["hot"]
    assert hot["min_clock_mhz"] < hot["top_clock_mhz"], "the hot run never throttled"
    assert 80.0 < hot["max_temp_c"] and not hot["shutdown"]
    assert _figures(nb) == 2  # latency histograms, clock/temperature timeline


def test_objectnav_tour(run_notebook):
    nb, s, work = run_notebook("objectnav_tour.ipynb", OBJECTNAV_PARAMS)
    assert s["families"] == ["apartment", "cluttered", "house", "office"]
    assert s["episodes"] == 4 * 3
    assert s["success_rate"] >= 0.9 and 0.5 < s["spl"] <= 1.0
    assert s["rgb_shape"] == [120, 160, 3]
    assert 0.0 <= s["depth_range"][0] <= s["depth_range"][1] <= 1.0
    ids = s["semantic_ids_at_stop"]  # instance ids (0: unannotated floor/ceiling)
    assert ids and 0 <= ids[0] and ids[-1] <= s["instances"] and ids[-1] > 0
    assert (work / "objectnav_data" / "val.json.gz").is_file()  # written in the cwd given
    assert _figures(nb) == 3  # maps, episode path, camera frames
