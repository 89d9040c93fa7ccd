"""Every notebook runs top to bottom on small parameters and computes sane figures.

Each notebook is executed with nbclient in a fresh kernel on *this* interpreter, by the code
``make notebooks`` uses (notebooks/execute.py: a kernelspec in a temporary JUPYTER_PATH points
at sys.executable, so a kernelspec elsewhere cannot run it with other packages). The parameter
cell (tagged "parameters") is replaced by small values; the last cell prints one JSON line that
the assertions read.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import pandas as pd
import pytest

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
_spec = importlib.util.spec_from_file_location("nb_execute", NOTEBOOKS / "execute.py")
nb_execute = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(nb_execute)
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


WHAT_IF_PARAMS = """
ARCH = "nano"
PROFILE = "jetson-agx-orin-32gb"
STEPS = 100
EXIT_LAYERS = (6, 12, 18)
EXIT_PROBS = (0.3, 0.1, 0.05)
CPU_LOADS = (0.0, 0.7)
THERMAL = (("fan", 25.0), ("passive", 80.0))  # nano draws ~11 W: only 80 C passive trips
THERMAL_SIM_S = 600.0
OUT_DIR = "output"
SEED = 0
"""
PAPER_VARIANTS = ("edgenav-qe",)  # one variant, one episode, priced on the nano: the smallest
PAPER_PARAMS = f"""
RESULTS = None
EPISODES = 1
ARCH = "nano"
VARIANTS = {PAPER_VARIANTS!r}
WORKERS = 1
OUT_DIR = "output"
"""


@pytest.fixture
def run_notebook(tmp_path, monkeypatch):
    """Execute a notebook with its parameter cell replaced; returns (notebook, last JSON, cwd)."""
    monkeypatch.setenv("JUPYTER_PATH", str(nb_execute.kernel_dir(tmp_path / "jupyter")))
    monkeypatch.setenv("EDGENAV_CACHE", str(tmp_path / "edgenav-cache"))
    monkeypatch.setenv("ORIN_EMU_CACHE", str(tmp_path / "orin-emu-cache"))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    work = tmp_path / "work"
    work.mkdir()

    def run(name: str, params: str, timeout: int = 120):
        nb = nb_execute.execute(NOTEBOOKS / name, work, timeout=timeout, params=params)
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


def test_every_notebook_has_a_test():
    tested = {"emulator_tour", "objectnav_tour", "what_if", "reproduce_the_paper"}
    assert {p.stem for p in NOTEBOOKS.glob("*.ipynb")} == tested


def test_notebooks_are_committed_with_their_outputs():
    """A code host shows what `make notebooks` computed: every code cell ran, plots included."""
    import nbformat

    for path in sorted(NOTEBOOKS.glob("*.ipynb")):
        nb = nbformat.read(path, as_version=4)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert all(c.execution_count for c in code), f"{path.name}: cells not executed"
        assert _figures(nb) >= 1, f"{path.name}: no plot in its outputs"


def test_what_if(run_notebook):
    nb, s, work = run_notebook("what_if.ipynb", WHAT_IF_PARAMS)
    modes = s["modes"]
    slowest = min(modes, key=lambda m: modes[m]["gpu_mhz"])  # the lowest clock cap
    assert max(modes, key=lambda m: modes[m]["mean_ms"]) == slowest
    assert min(modes, key=lambda m: modes[m]["mean_ms"]) == max(
        modes, key=lambda m: modes[m]["gpu_mhz"]
    )
    cool, hot = s["heat"]["fan 25 C"], s["heat"]["passive 80 C"]
    assert cool["min_mhz"] == s["top_mhz"] and cool["max_c"] < s["trip_c"]
    assert hot["min_mhz"] < s["top_mhz"] and hot["max_c"] >= s["trip_c"], "never throttled"
    assert s["cpu_load_ms"][1] > s["cpu_load_ms"][0]
    assert set(s["modules"]) >= {"jetson-agx-orin-32gb", "jetson-orin-nano-8gb"}
    assert s["modules"]["jetson-orin-nano-8gb"] > s["modules"]["jetson-agx-orin-32gb"]
    onnx = s["onnx"]  # the graph built in the notebook, priced by the API and by the CLI
    assert onnx["api_ms"] == pytest.approx(onnx["cli_ms"], rel=1e-9)
    assert onnx["emulated_gflop"] == pytest.approx(onnx["shape_gflop"], rel=0.01)
    assert Path(onnx["file"]).is_relative_to((work / "output").resolve())
    assert _figures(nb) == 3  # power modes, clock timelines, modules


def test_reproduce_the_paper(run_notebook):
    from edgenav.profile import paper

    nb, s, work = run_notebook("reproduce_the_paper.ipynb", PAPER_PARAMS, timeout=900)
    folder = Path(s["folder"])
    assert folder.is_relative_to((work / "output").resolve())  # the small run, written there
    written = pd.read_csv(folder / "summary.csv")
    assert s["rows"] == s["summary_csv_rows"] == list(written.name)
    assert s["variants"] == list(PAPER_VARIANTS)
    assert all(s["agree"].values()), s["agree"]  # rebuilt columns = the folder's summary
    assert s["episodes"] == len(pd.read_parquet(folder / "episodes.parquet")) == 1
    assert s["paper_ms"] == {v: paper.TABLE1[v][1] for v in PAPER_VARIANTS}
    assert (folder / "report.html").is_file()
    assert _figures(nb) == 2  # ours beside the paper, latency CDF
    written_at = (folder / "summary.csv").stat().st_mtime_ns
    given = PAPER_PARAMS.replace("RESULTS = None", f"RESULTS = {str(folder)!r}")
    _, again, _ = run_notebook("reproduce_the_paper.ipynb", given)
    assert again["folder"] == s["folder"] and again["rows"] == s["rows"]
    assert (folder / "summary.csv").stat().st_mtime_ns == written_at  # read, not run again
