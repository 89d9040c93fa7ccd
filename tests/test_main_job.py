"""edgenav profile / sweep: same numbers in one process, after a kill + --resume and on a Dask
LocalCluster; the --json contract; one-line errors with exit status 2.

The trained folder is the shipped one (``$EDGENAV_TEST_CHECKPOINT`` overrides it); the runs are
tiny (two variants, three episodes in chunks of two, priced on the nano only) so the module
takes a few minutes.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from edgenav.cli import main
from edgenav.profile.execute import Serial, make_executor
from edgenav.profile.spec import NANO, EmuSpec, EvalSpec, folder_id
from edgenav.profile.studies import Base, Study, run, standard_figures, variant_cells

VARIANTS = ("fp16", "edgenav-qe")
EPISODES = 3  # in chunks of 2: two navigation units per variant


def _checkpoint() -> Path:
    from edgenav.model.trained import TrainedLAM

    # the shipped folder is part of the repository: its absence is a failure, not a skip
    return TrainedLAM.open(os.environ.get("EDGENAV_TEST_CHECKPOINT") or None).root


def tiny_study() -> Study:
    return Study(
        "tiny", "two variants", "tiny", lambda b: variant_cells(b, VARIANTS), standard_figures
    )


def tiny_base(root: Path) -> Base:
    spec = EvalSpec("edgenav-qe", str(root), folder_id(root), "apartment", EPISODES, chunk=2)
    return Base(spec, EmuSpec(arch=NANO), (11,))


def numbers(outcome) -> dict:
    """Everything a run reports, without where it was written (steps as CSV text: NaN entropies
    of heads a step never reached compare equal)."""
    return {
        "rows": json.dumps(outcome.rows, sort_keys=True, default=str),
        "tests": json.dumps(outcome.tests, sort_keys=True),
        "steps": [r.steps.to_csv(index=False) for r in outcome.results],
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted single-process run: (folder, its numbers, its outcome)."""
    root = _checkpoint()
    out = tmp_path_factory.mktemp("profile-ref")
    outcome = run(tiny_study(), tiny_base(root), Serial(), out, resume=False)
    return root, numbers(outcome), outcome


SCRIPT = """
import sys
from pathlib import Path
sys.path.insert(0, {tests!r})
from test_main_job import tiny_base, tiny_study
from edgenav.profile.execute import Serial
from edgenav.profile.studies import run
run(tiny_study(), tiny_base(Path({root!r})), Serial(), Path({out!r}), resume=True)
"""


def test_killed_run_resumes_to_the_same_numbers(reference, tmp_path):
    root, expected, _ = reference
    script = SCRIPT.format(tests=str(Path(__file__).parent), root=str(root), out=str(tmp_path))
    proc = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and proc.poll() is None:
        done = list(tmp_path.glob("tiny-*/units/eval-*.pkl"))
        if done:
            break
        time.sleep(0.2)
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    left = list(tmp_path.glob("tiny-*/units/*.pkl"))
    assert 1 <= len(left) < 2 * len(VARIANTS), left  # killed part-way, no unit half-written
    resumed = run(tiny_study(), tiny_base(root), Serial(), tmp_path, resume=True)
    assert numbers(resumed) == expected
    table = pd.read_parquet(resumed.store.root / "episodes.parquet")
    assert len(table) == EPISODES * len(VARIANTS)
    assert not table.duplicated(["cell", "seed", "index"]).any()


def test_dask_local_cluster_gives_the_same_numbers(reference, tmp_path):
    import distributed  # a declared dependency (dask[distributed]): missing is a failure

    root, expected, _ = reference
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        executor = make_executor(scheduler=cluster.scheduler_address)
        try:
            outcome = run(tiny_study(), tiny_base(root), executor, tmp_path, resume=False)
        finally:
            executor.close()
    assert numbers(outcome) == expected


def test_json_contract_and_report(reference):
    from edgenav.profile.options import contract

    root, _, outcome = reference
    obj = json.loads(contract(outcome, tiny_base(root)))
    assert set(obj) == {
        "variants",
        "profile",
        "power_mode",
        "arch",
        "episodes",
        "seeds",
        "results_dir",
    }
    keys = {
        "name",
        "precision",
        "latency_ms",
        "peak_memory_gb",
        "success_rate",
        "spl",
        "soft_spl",
        "achieved_tflops",
        "exit_ratio",
        "energy_mj_per_step",
        "meets_budget",
    }
    assert [v["name"] for v in obj["variants"]] == list(VARIANTS)
    assert all(set(v) == keys for v in obj["variants"])
    assert set(obj["variants"][0]["latency_ms"]) == {"mean", "ci95", "p50", "p95", "p99"}
    folder = Path(obj["results_dir"])
    for name in (
        "steps.parquet",
        "episodes.parquet",
        "summary.csv",
        "summary.json",
        "report.md",
        "report.html",
    ):
        assert (folder / name).is_file(), name
    assert "data:image/png;base64" in (folder / "report.html").read_text()


@pytest.mark.parametrize(
    "argv",
    [
        ["profile", "--episodes", "0"],
        ["profile", "--episodes", "1001"],
        ["profile", "--seeds", "x"],
        ["profile", "--cpu-load", "1.5"],
        ["profile", "--profile", "no-such-board"],
        ["profile", "--memory-gb", "-1"],
        ["profile", "--workers", "-1"],
        ["profile", "--checkpoint", "/nonexistent"],
        ["sweep", "no-such-sweep"],
        ["profile", "--run-id", "a/b"],
    ],
)
def test_bad_arguments_are_one_line_errors(argv, capsys):
    try:
        status = main(argv)
    except SystemExit as stop:  # argparse's own errors exit from the parser
        status = stop.code
    assert status == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error" in err, err


def test_sweep_registry_is_the_only_list():
    from edgenav.cli import build_parser
    from edgenav.profile.sweeps import SWEEPS, docs_table

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert docs_table() in readme, "README's sweep table: paste edgenav.profile.sweeps.docs_table()"
    parser = build_parser(["sweep"])
    sub = next(a for a in parser._actions if a.dest == "command").choices["sweep"]
    name = next(a for a in sub._actions if a.dest == "name")
    assert tuple(name.choices) == SWEEPS.names()


def fake_base() -> Base:
    spec = EvalSpec("edgenav-qe", "/nowhere", "0" * 16, "apartment", 3)
    return Base(spec, EmuSpec(), (11,))


@pytest.mark.parametrize("name", ["tau", "exits", "scenes", "ablation", "stress", "profiles"])
def test_each_sweep_builds_distinct_cells(name):
    from edgenav.profile.sweeps import SWEEPS

    cells = SWEEPS.get(name).cells(fake_base())
    labels = [c.label for c in cells]
    assert len(cells) >= 4 and len(set(labels)) == len(labels)
    assert len({(c.eval, c.emus) for c in cells}) == len(cells)  # no two cells compute the same


def test_pareto_front_and_depth_mapping():
    import numpy as np

    from edgenav.profile.plots import pareto_front
    from edgenav.profile.pricing import to_arch_depth

    assert pareto_front([(100, 0.8), (80, 0.8), (120, 0.9), (90, 0.7)]) == [1, 2]
    layers = to_arch_depth(np.array([6, 12, 18, 24]), lam_depth=24, arch_depth=32)
    assert layers.tolist() == [6, 12, 18, 32]
