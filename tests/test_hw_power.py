"""Power model and RC thermal model with the DVFS governor."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orin_emu.calibration import gemm_kernel
from orin_emu.errors import EmuError
from orin_emu.hardware import KernelTable
from orin_emu.power import (
    Activity,
    ThermalModel,
    cpu_core_power_w,
    gpu_voltage_frac,
    module_power_w,
)
from orin_emu.profile import load_profile

NX = load_profile("jetson-orin-nx-16gb")
SUPER = NX.mode("MAXN_SUPER")
AGX = load_profile("jetson-agx-orin-64gb")


def test_heats_toward_ambient_plus_p_times_r():
    th = ThermalModel(NX, SUPER, ambient_c=30.0, enabled=False)
    p = 10.0
    target = 30.0 + p * th.r
    th.step(th.tau_s, p)
    assert th.temp_c == pytest.approx(target - (target - 30.0) * math.exp(-1), rel=1e-9)
    th.step(20 * th.tau_s, p)
    assert th.temp_c == pytest.approx(target, abs=1e-3)
    th.step(20 * th.tau_s, 0.0)
    assert th.temp_c == pytest.approx(30.0, abs=1e-3)


def test_many_small_steps_equal_one_big_step():
    a, b = ThermalModel(NX, SUPER), ThermalModel(NX, SUPER)
    for _ in range(1000):
        a.step(0.05, 20.0)
    b.step(50.0, 20.0)
    assert a.temp_c == pytest.approx(b.temp_c, rel=1e-9)
    assert a.time_s == pytest.approx(50.0)


def test_throttles_at_trip_and_recovers_with_hysteresis():
    th = ThermalModel(NX, SUPER, cooling="passive")
    top = th.clock_mhz
    hot = (NX.thermal.trip_c + 10 - th.ambient_c) / th.r  # steady state 10 C above trip
    while th.temp_c <= NX.thermal.trip_c:
        assert th.clock_mhz == top
        th.step(0.1, hot)
    th.step(0.2, hot)
    assert th.throttled and th.clock_mhz < top
    # cool down: the clock stays low until the temperature falls below release_c
    seen_release = False
    for _ in range(100000):
        th.step(0.1, 0.0)
        if th.temp_c >= NX.thermal.release_c:
            assert th.clock_mhz < top or seen_release
        else:
            seen_release = True
        if th.clock_mhz == top:
            break
    assert seen_release and th.clock_mhz == top and th.temp_c < NX.thermal.release_c


def test_governor_steps_one_ladder_step_per_interval():
    th = ThermalModel(NX, SUPER)
    th.temp_c = NX.thermal.trip_c + 5
    th.step(NX.thermal.dvfs_interval_ms * 1e-3 * 3, 200.0)
    assert th.level == th.cap_level - 3


def test_clock_cap_snaps_down_to_the_ladder_and_is_never_exceeded():
    th = ThermalModel(AGX, AGX.mode("MAXN"), clock_cap=0.8)  # 1040 MHz -> 1020
    assert th.clock_mhz == 1020
    for _ in range(200):
        th.step(0.1, 0.0)
        assert th.clock_mhz <= 1020
    assert ThermalModel(AGX, AGX.mode("MAXN"), clock_cap=1.0).clock_mhz == 1300
    assert ThermalModel(AGX, AGX.mode("MAXN"), clock_cap=0.01).clock_mhz == 306  # lowest step


def test_disabled_thermal_keeps_the_clock():
    th = ThermalModel(NX, SUPER, enabled=False)
    th.step(3600.0, 500.0)
    assert th.temp_c > NX.thermal.shutdown_c and th.clock_mhz == 1173


def test_shutdown_flag():
    th = ThermalModel(NX, SUPER)
    th.step(3600.0, 500.0)
    assert th.shutdown and th.clock_mhz == SUPER.gpu_clock_steps_mhz[0]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"ambient_c": 120.0}, "ambient_c"),
        ({"cooling": "water"}, "fan, passive"),
        ({"clock_cap": 1.5}, "clock_cap"),
    ],
)
def test_bad_thermal_options(kwargs, match):
    with pytest.raises(EmuError, match=match):
        ThermalModel(NX, SUPER, **kwargs)


def test_passive_runs_hotter_than_fan():
    fan, passive = (
        ThermalModel(NX, SUPER, cooling="fan"),
        ThermalModel(NX, SUPER, cooling="passive"),
    )
    assert passive.steady_state_c(20.0) > fan.steady_state_c(20.0)


def test_voltage_is_linear_in_clock_across_the_ladder():
    ladder = NX.gpu_clock_ladder_mhz
    assert gpu_voltage_frac(NX, ladder[-1]) == 1.0
    assert gpu_voltage_frac(NX, ladder[0]) == NX.power.v_min_frac
    mid = (ladder[0] + ladder[-1]) / 2
    assert gpu_voltage_frac(NX, mid) == pytest.approx((1 + NX.power.v_min_frac) / 2)
    assert cpu_core_power_w(NX, NX.cpu_max_mhz) == NX.power.cpu_core_active_w
    assert cpu_core_power_w(NX, 1497.6) < NX.power.cpu_core_active_w * 1497.6 / NX.cpu_max_mhz


def test_kernel_energy_matches_module_dynamic_power():
    """sum(energy_j) / busy time == module power above idle for the same activity."""
    k = gemm_kernel(2048, 4096, 4096)
    table = KernelTable.from_kernels([k])
    clock = 918.0
    t = table.times_s(NX, SUPER, clock)
    e = table.energy_j(NX, SUPER, clock, t)[0]
    act = Activity(1.0, {"fp16": k.flops / t[0]}, table.dram_bytes(NX, SUPER)[0] / t[0])
    dynamic = module_power_w(NX, SUPER, clock, act) - module_power_w(NX, SUPER, clock, Activity())
    assert e / t[0] == pytest.approx(dynamic, rel=1e-9)


def test_module_power_rises_with_activity_and_rejects_unknown_pipe():
    idle = module_power_w(NX, SUPER, 1173, Activity())
    assert idle == pytest.approx(NX.power.static_w + NX.power.gpu_idle_w)
    busy = module_power_w(NX, SUPER, 1173, Activity(1.0, {"fp16": 1e13}, 5e10, 4))
    assert busy > idle + 10
    with pytest.raises(EmuError, match="fp8"):
        module_power_w(NX, SUPER, 1173, Activity(1.0, {"fp8": 1e12}))


@settings(max_examples=30, deadline=None)
@given(p=st.floats(0, 60), dt=st.floats(0.001, 5.0), n=st.integers(1, 50))
def test_temperature_stays_between_ambient_and_steady_state(p, dt, n):
    th = ThermalModel(NX, SUPER, enabled=False)
    for _ in range(n):
        th.step(dt, p)
    assert th.ambient_c - 1e-9 <= th.temp_c <= th.steady_state_c(p) + 1e-9
