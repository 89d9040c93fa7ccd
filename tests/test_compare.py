"""`edgenav compare`: a grid of emulate runs in one table; each row is the single emulate run
of its settings, verdicts follow the budgets, bad values are one line, and files land."""

from __future__ import annotations

import csv
import json

import pytest

from edgenav.cli import main

RUN = ["--workload", "nav-step", "--steps", "3"]
PROFILE = "jetson-orin-nx-16gb"


@pytest.fixture(scope="module")
def arch(tmp_path_factory, tiny_vla):
    """A tiny VLA deep enough for the variants' exits (6/12/18)."""
    cfg = {**tiny_vla, "name": "tiny-vla-deep"}
    cfg["text_config"] = {**cfg["text_config"], "num_hidden_layers": 20}
    path = tmp_path_factory.mktemp("deep") / "config.json"
    path.write_text(json.dumps(cfg))
    return str(path)


def _cli(capsys, *argv) -> tuple[int, str, str]:
    try:  # argparse's own errors exit through SystemExit
        code = main([str(a) for a in argv])
    except SystemExit as stop:
        code = stop.code
    out = capsys.readouterr()
    return code, out.out, out.err


def _compare(capsys, arch, out, *extra) -> dict:
    argv = ["compare", "--arch", arch, "--profiles", PROFILE, *RUN, "--out", out, "--json"]
    code, stdout, err = _cli(capsys, *argv, *extra)
    assert code == 0, err
    return json.loads(stdout)


GRID = ["--variants", "fp16,edgenav-qe", "--power-modes", "25W,15W"]


def test_rows_equal_single_emulate_runs_and_files_are_written(capsys, arch, tmp_path):
    result = _compare(capsys, arch, tmp_path / "r", *GRID, "--p95-ms", "1e6")
    rows = result["rows"]
    assert len(rows) == 4 and [r["p95_ms"] for r in rows] == sorted(r["p95_ms"] for r in rows)
    for row in rows:
        argv = ["emulate", "--arch", arch, "--variant", row["config"], "--profile", PROFILE]
        code, out, _ = _cli(capsys, *argv, "--power-mode", row["power_mode"], *RUN, "--json")
        single = json.loads(out)
        assert code == 0
        assert row["p95_ms"] == single["latency_ms"]["p95"]
        assert row["peak_memory_gb"] == single["peak_memory_gb"]
        assert row["energy_mj_per_step"] == single["energy_mj_per_step"]
        assert row["parts"] == single["inputs"]["parts"]
    with open(tmp_path / "r" / "summary.csv") as f:
        assert [r["config"] for r in csv.DictReader(f)] == [r["config"] for r in rows]
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["rows"] == rows
    assert (tmp_path / "r" / "plot.png").read_bytes()[:4] == b"\x89PNG"


def test_verdicts_flip_when_a_budget_tightens(capsys, arch, tmp_path):
    loose = _compare(capsys, arch, tmp_path / "a", "--precisions", "fp16", "--p95-ms", "1e6",
                     "--memory-gb", "1000", "--energy-mj", "1e9")  # fmt: skip
    tight = _compare(capsys, arch, tmp_path / "b", "--precisions", "fp16", "--p95-ms", "1e-3",
                     "--memory-gb", "1e-3", "--energy-mj", "1e-3")  # fmt: skip
    for budget in ("p95_ms", "memory_gb", "energy_mj"):
        assert loose["rows"][0][f"{budget}_verdict"] == "pass"
        assert tight["rows"][0][f"{budget}_verdict"] == "fail"


def test_a_model_that_does_not_fit_fails_every_budget(capsys, tmp_path, tiny_vla):
    """A 1M-token vocabulary at width 4096 (8.2 GB of FP16 embeddings) does not fit a Nano 8GB."""
    cfg = {**tiny_vla, "name": "tiny-vla-wide-vocab"}
    cfg["text_config"] = {**cfg["text_config"], "vocab_size": 1_000_000, "hidden_size": 4096}
    cfg["projector_config"] = {**cfg["projector_config"], "output_dim": 4096}
    (tmp_path / "big.json").write_text(json.dumps(cfg))
    argv = ["compare", "--arch", tmp_path / "big.json", "--precisions", "fp16", "--profiles",
            "jetson-orin-nano-8gb", *RUN, "--p95-ms", "1e6", "--energy-mj", "1e9"]  # fmt: skip
    code, out, err = _cli(capsys, *argv, "--out", tmp_path / "r")
    assert code == 0, err
    line = out.splitlines()[1]
    assert "False" in line and line.count("fail (does not fit)") == 2
    (row,) = json.loads((tmp_path / "r" / "summary.json").read_text())["rows"]
    assert row["p95_ms"] is None and row["energy_mj_per_step"] is None  # listed, not emulated


def test_default_folder_is_named_by_the_settings(capsys, arch, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, _ = _cli(capsys, "compare", "--arch", arch, "--profiles", PROFILE, *RUN)
    assert code == 0
    (folder,) = (tmp_path / "results").iterdir()
    assert folder.name.startswith("compare-") and folder.name in out
    assert {p.name for p in folder.iterdir()} == {"summary.csv", "summary.json", "plot.png"}


@pytest.mark.parametrize(
    "extra",
    [
        ["--variants", "fp16,nope"],
        ["--precisions", "int3"],
        ["--variants", "fp16", "--precisions", "nf4"],
        ["--power-modes", "99W"],
        ["--p95-ms", "-5"],
        ["--memory-gb", "nan"],
        ["--variants", "fp16,"],
        ["--steps", "0"],
    ],
)
def test_bad_values_are_one_line_exit_2(capsys, arch, tmp_path, extra):
    argv = ["compare", "--arch", arch, "--profiles", PROFILE, *RUN, "--out", tmp_path / "x"]
    code, out, err = _cli(capsys, *argv, *extra)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "error" in err
    assert not (tmp_path / "x").exists()


def test_exit_probs_reach_only_the_variants_that_exit(capsys, arch, tmp_path):
    result = _compare(
        capsys, arch, tmp_path / "r", "--variants", "fp16,edgenav-qe", "--exit-probs", "1,0,0"
    )
    depth = {r["config"]: r["mean_depth"] for r in result["rows"]}
    assert depth == {"fp16": 20, "edgenav-qe": 6}
