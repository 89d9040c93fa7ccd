"""Calibration: the stored fit is reproducible, and every microbench/power point is within 10%."""

from __future__ import annotations

import json

import pytest

from orin_emu import calibration as cal
from orin_emu.errors import EmuError
from orin_emu.hardware import EFFICIENCY_PATH
from orin_emu.profile import load_profile

HW_POINTS = [
    "dram-read-bw",
    "bf16-gemm",
    "fp32-fma",
    "launch-gemm",
    "launch-attn",
    "dram-eff",
    "agx32-maxn-gpu-rail",
    "agx32-maxn-cpu-rail",
    "nx16-soak.power_w",
    "nx16-soak.tj_max_c",
]


def test_stored_fit_equals_refit():
    assert json.loads(EFFICIENCY_PATH.read_text()) == cal.fit()


def test_every_fitted_value_names_its_calibration_point_or_assumption():
    data = json.loads(EFFICIENCY_PATH.read_text())
    ids = set(cal.calibration_points())
    for section in ("gpu", "fitted"):
        for key, entry in data[section].items():
            why = {"fitted_to", "derived_from", "assumption"} & set(entry)
            assert why, key
            for pid in entry.get("fitted_to", "").split(", "):
                assert not pid or cal.split_id(pid)[0] in ids, (key, pid)


@pytest.mark.parametrize("point", HW_POINTS)
def test_point_within_10_percent(point):
    (row,) = cal.calibration_report([point])
    assert abs(row["error_pct"]) <= 10.0, row


def test_profiles_use_the_fitted_values():
    data = json.loads(EFFICIENCY_PATH.read_text())["fitted"]
    agx32, nx = load_profile("jetson-agx-orin-32gb"), load_profile("jetson-orin-nx-16gb")
    assert agx32.power.pj_per_flop_fp16 == data["agx32.pj_per_flop_fp16"]["value"]
    assert nx.thermal.r_c_per_w["fan"] == data["nx16.r_fan_c_per_w"]["value"]


def test_nx_soak_has_no_clock_drop():
    soak = cal.nx16_soak()
    assert (
        soak["min_clock_mhz"] == load_profile("jetson-orin-nx-16gb").mode("MAXN_SUPER").gpu_max_mhz
    )
    assert soak["tj_max_c"] < load_profile("jetson-orin-nx-16gb").thermal.trip_c
    # 45 minutes is many heatsink time constants: the two-node model ends at ambient + P * R_total
    assert soak["tj_max_c"] == pytest.approx(cal.measured("nx16-soak.tj_max_c"), abs=0.05)


def test_range_error_is_zero_inside_and_distance_outside():
    assert cal.error_pct((33.4, 34.1), 33.8) == 0.0
    assert cal.error_pct((33.4, 34.1), 30.06) == pytest.approx(-10.0)
    assert cal.error_pct((4.8, 5.2), 5.72) == pytest.approx(10.0)
    assert cal.error_pct(20.0, 22.0) == pytest.approx(10.0)


def test_report_rows_for_given_predictors():
    points = {"tinyllama-1.1b-w4a16-decode": lambda: 135.0}
    (row,) = cal.calibration_report(points=points)
    assert row == {
        "id": "tinyllama-1.1b-w4a16-decode",
        "measured": 150.0,
        "predicted": 135.0,
        "error_pct": pytest.approx(-10.0),
        "unit": "tokens/s",
    }
    with pytest.raises(EmuError, match="unknown calibration point"):
        cal.calibration_report(points={"made-up-point": lambda: 1.0})
    with pytest.raises(EmuError, match="no predictor"):
        cal.calibration_report(["llama-3.2-3b-w4a16-decode"], points=points)


def test_every_calibration_point_has_one_predictor():
    """The hardware and end-to-end predictors together cover the calibration set, once each."""
    from orin_emu.runtime_fit import POINTS

    ids = set(cal.predictors())
    assert len(ids) == len(cal.HARDWARE_POINTS) + len(POINTS)
    assert {cal.split_id(i)[0] for i in ids} == set(cal.calibration_points())


def test_write_fit_and_report_cli(tmp_path, capsys):
    out = tmp_path / "eff.json"
    cal.write_fit(out)
    assert json.loads(out.read_text()) == json.loads(EFFICIENCY_PATH.read_text())
    assert not list(tmp_path.glob("*.tmp"))
    assert cal.main(["report"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(cal.predictors()) and lines[0].startswith("dram-read-bw")
