"""Every calibration point (hardware microbenchmarks, power, end-to-end decode) within 10%."""

from __future__ import annotations

import json

import pytest

from edgenav.cli import main


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("ORIN_EMU_CACHE", str(tmp_path_factory.mktemp("orin_emu_cache")))
    from orin_emu import runtime_fit  # noqa: F401  (registers the decode points)
    from orin_emu.calibration import calibration_report

    runtime_fit._model.cache_clear()
    yield calibration_report()
    mp.undo()


def test_every_point_within_ten_percent(report):
    ids = {row["id"] for row in report}
    assert {
        "llama-3.2-1b-w4a16-decode",
        "llama-3.2-3b-w4a16-decode",
        "tinyllama-1.1b-w4a16-decode",
        "dram-read-bw",
        "bf16-gemm",
    } <= ids
    bad = {r["id"]: round(r["error_pct"], 2) for r in report if abs(r["error_pct"]) > 10.0}
    assert not bad


def test_runtime_fit_provenance():
    from orin_emu.calibration import calibration_points
    from orin_emu.runtime import get_runtime
    from orin_emu.runtime_fit import FIT_PATH, FITTED

    fit = json.loads(FIT_PATH.read_text())["runtimes"]
    for name, entry in fit.items():
        assert set(entry["params"]) <= set(FITTED)  # only the parameters nothing else pins
        assert set(entry["fitted_to"]) <= set(calibration_points())
        runtime = get_runtime(name)
        assert all(getattr(runtime, k) == v for k, v in entry["params"].items())
    assert get_runtime("mlc", fitted=False).token_us == 0.0  # the default is not the fit


def test_calibrate_command_prints_every_point(report, capsys):
    assert main(["calibrate"]) == 0
    out = capsys.readouterr().out
    for row in report:
        assert row["id"] in out
    assert "error %" in out and f"{len(report)} points" in out
