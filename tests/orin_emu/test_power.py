"""Power model, two-node RC thermal model and the step_wise DVFS governor."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from orin_emu.calibration import gemm_activity, gemm_kernel
from orin_emu.errors import EmuError
from orin_emu.hardware import KernelTable
from orin_emu.power import (
    Activity,
    ThermalModel,
    check_thermal_options,
    cpu_core_power_w,
    gpu_dynamic_scales,
    gpu_voltage_frac,
    module_power_w,
)
from orin_emu.profile import PROFILES_DIR, load_profile

NX = load_profile("jetson-orin-nx-16gb")
SUPER = NX.mode("MAXN_SUPER")
AGX = load_profile("jetson-agx-orin-64gb")
TRIP, RELEASE = NX.thermal.trip_c, NX.thermal.release_c
POLL_S = NX.thermal.dvfs_interval_ms * 1e-3


def test_step_response_has_a_fast_die_rise_and_a_slow_heatsink_tail():
    th = ThermalModel(NX, SUPER, ambient_c=30.0, enabled=False)
    fast, slow = th.rc.time_constants_s
    assert fast < 2.0 and slow > 100 * fast
    p, r_jh = 10.0, NX.thermal.r_jh_c_per_w
    th.step(5 * fast, p)  # the die has risen by ~P * R_jh, the heatsink has hardly moved
    assert th.temp_c - 30.0 == pytest.approx(p * r_jh, rel=0.1)
    assert th.heatsink_c - 30.0 < 0.03 * p * th.rc.r_ha
    th.step(slow, p)  # the tail: one slow time constant later ~63% of the heatsink's way
    assert th.heatsink_c - 30.0 == pytest.approx(p * th.rc.r_ha * (1 - np.exp(-1)), rel=0.02)
    th.step(30 * slow, p)
    assert th.temp_c == pytest.approx(30.0 + p * th.r, abs=1e-6)  # ambient + P * R_total
    assert th.temp_c == pytest.approx(th.steady_state_c(p), abs=1e-6)
    assert th.heatsink_c == pytest.approx(30.0 + p * th.rc.r_ha, abs=1e-6)
    th.step(30 * slow, 0.0)
    assert th.temp_c == pytest.approx(30.0, abs=1e-6)


@pytest.mark.parametrize("h", [0.0, 0.01, POLL_S, 1.0, 37.0, 900.0])
def test_closed_form_equals_the_matrix_exponential(h):
    """x' = A x + b P integrated by scipy's expm of the augmented matrix [[A, b], [0, 0]]."""
    t = AGX.thermal
    th = ThermalModel(AGX, AGX.mode("MAXN"), cooling="passive", enabled=False)
    c_j, c_h, r_jh, r_ha = t.c_die_j_per_c, t.c_j_per_c, t.r_jh_c_per_w, th.rc.r_ha
    aug = np.zeros((3, 3))
    aug[:2, :2] = [
        [-1 / (c_j * r_jh), 1 / (c_j * r_jh)],
        [1 / (c_h * r_jh), -(1 / r_jh + 1 / r_ha) / c_h],
    ]
    aug[0, 2] = 1 / c_j
    for rise, p in (((0.0, 0.0), 25.0), ((40.0, 31.0), 3.0), ((5.0, 20.0), 60.0)):
        want = scipy.linalg.expm(aug * h) @ np.array([*rise, p])
        assert th.rc.advance(*rise, h, p) == pytest.approx(tuple(want[:2]), rel=1e-9, abs=1e-12)


def test_many_small_steps_equal_one_big_step():
    a, b = ThermalModel(NX, SUPER), ThermalModel(NX, SUPER)
    for _ in range(1000):
        a.step(0.05, 20.0)
    b.step(50.0, 20.0)
    assert (a.temp_c, a.heatsink_c) == pytest.approx((b.temp_c, b.heatsink_c), rel=1e-9)
    assert a.time_s == pytest.approx(50.0)


def _clock_power(profile, mode_name):
    """Module power at each ladder clock for a compute-bound GEMM load (work rate ~ clock)."""
    mode = profile.mode(mode_name)
    top = gemm_activity(profile, mode_name)
    watts = {}
    for f in mode.gpu_clock_steps_mhz:
        s = 0.5 * f / mode.gpu_max_mhz  # half duty cycle: a nav loop's GPU share
        act = Activity(0.5, {"fp16": top.flops_per_s["fp16"] * s}, top.dram_bytes_per_s * s)
        watts[f] = module_power_w(profile, mode, f, act)
    return mode, watts


def test_sustained_overload_settles_at_an_intermediate_clock_near_the_trip():
    mode, watts = _clock_power(AGX, "MAXN")
    th = ThermalModel(AGX, mode, ambient_c=50.0, cooling="passive")
    trip, release = AGX.thermal.trip_c, AGX.thermal.release_c
    ladder = mode.gpu_clock_steps_mhz
    assert th.steady_state_c(watts[ladder[-1]]) > trip + 30  # far beyond the cooling at full clock
    # physics: the highest clock whose steady state is below the trip, inside the hysteresis band
    expect = max(f for f in ladder if th.steady_state_c(watts[f]) <= trip)
    assert release <= th.steady_state_c(watts[expect]) and ladder[0] < expect < ladder[-1]
    poll = AGX.thermal.dvfs_interval_ms * 1e-3
    log = []
    for _ in range(int(3 * 3600 / poll)):  # 3 hours, power follows the clock every poll
        th.step(poll, watts[th.clock_mhz])
        log.append((th.temp_c, th.clock_mhz))
    temps, clocks = zip(*log[len(log) * 2 // 3 :], strict=True)  # the last hour
    assert Counter(clocks) == {expect: len(clocks)}  # settled on one step, neither max nor min
    assert trip - 5 <= min(temps) and max(temps) <= trip + 0.5
    assert min(c for _, c in log) == expect  # stepped down to it without overshooting
    assert max(t for t, _ in log) < trip + 1 and not th.shutdown


def test_steady_start_is_where_a_long_run_settles():
    """--thermal-start steady: the fixed point power -> temperature -> clock is the step the
    3-hour run above settles on, both nodes at that step's steady temperatures; a number is
    both nodes at that temperature, the governor at the cap (old code: every run began cold)."""
    mode, watts = _clock_power(AGX, "MAXN")
    ladder = mode.gpu_clock_steps_mhz
    th = ThermalModel(AGX, mode, ambient_c=50.0, cooling="passive")
    expect = max(f for f in ladder if th.steady_state_c(watts[f]) <= AGX.thermal.trip_c)
    th.start("steady", lambda f: watts[f])
    assert th.clock_mhz == expect and th.throttled
    assert th.temp_c == pytest.approx(th.steady_state_c(watts[expect]))
    assert th.heatsink_c == pytest.approx(50.0 + watts[expect] * th.rc.r_ha)
    before = (th.temp_c, th.heatsink_c)
    th.step(600.0, watts[expect])  # ten minutes at that power: nothing moves
    assert (th.temp_c, th.heatsink_c) == pytest.approx(before) and th.clock_mhz == expect
    cool = ThermalModel(AGX, mode, ambient_c=25.0, cooling="fan")
    cool.start("steady", lambda f: watts[f])  # below the trip at the cap: no throttling
    assert cool.clock_mhz == ladder[-1] and cool.temp_c < AGX.thermal.trip_c
    warm = ThermalModel(AGX, mode, ambient_c=25.0)
    warm.start(70.0, lambda f: pytest.fail("a temperature start needs no power"))
    assert (warm.temp_c, warm.heatsink_c, warm.clock_mhz) == (70.0, 70.0, ladder[-1])


def test_rising_above_trip_steps_down_once_per_poll():
    th = ThermalModel(NX, SUPER)
    p = 40.0  # more than the heatsink sheds at 80 C: the junction keeps rising
    th.temp_c, th.heatsink_c = TRIP + 1, TRIP + 1 - p * NX.thermal.r_jh_c_per_w
    th.step(POLL_S * 3, p)
    assert th.level == th.cap_level - 3 and TRIP < th.temp_c < NX.thermal.shutdown_c


def test_falling_above_trip_holds_the_clock():
    th = ThermalModel(NX, SUPER)
    th.temp_c = th.heatsink_c = TRIP + 3
    th.step(POLL_S * 10, 0.0)  # the first poll sees a rise from ambient: one step; then falling
    assert th.temp_c > TRIP and th.level == th.cap_level - 1


def test_throttles_at_trip_and_recovers_with_hysteresis():
    th = ThermalModel(NX, SUPER, cooling="passive")
    top = th.clock_mhz
    hot = (TRIP + 10 - th.ambient_c) / th.r  # steady state 10 C above trip
    while th.temp_c <= TRIP:
        assert th.clock_mhz == top
        th.step(POLL_S, hot)
    th.step(2 * POLL_S, hot)
    assert th.throttled and th.clock_mhz < top
    # cool down: the clock holds between release and trip, and rises only below release_c
    low, seen_release = th.clock_mhz, False
    for _ in range(100000):
        th.step(POLL_S, 0.0)
        if th.temp_c >= RELEASE:
            assert th.clock_mhz <= low or seen_release
        else:
            seen_release = True
        if th.clock_mhz == top:
            break
    assert seen_release and th.clock_mhz == top and th.temp_c < RELEASE


def test_clock_cap_snaps_down_to_the_ladder_and_is_never_exceeded():
    th = ThermalModel(AGX, AGX.mode("MAXN"), clock_cap=0.8)  # 1040 MHz -> 1020
    assert th.clock_mhz == 1020
    for _ in range(200):
        th.step(0.1, 0.0)
        assert th.clock_mhz <= 1020
    assert ThermalModel(AGX, AGX.mode("MAXN"), clock_cap=1.0).clock_mhz == 1300
    assert ThermalModel(AGX, AGX.mode("MAXN"), clock_cap=0.05).clock_mhz == 306  # lowest step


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
        ({"ambient_c": 120.0}, "--ambient-c 120.0"),
        ({"cooling": "water"}, "fan, passive"),
        ({"clock_cap": 1.5}, "--clock-cap 1.5"),
        ({"clock_cap": 0.01}, "--clock-cap 0.01"),
    ],
)
def test_bad_thermal_options(kwargs, match):
    with pytest.raises(EmuError, match=match):
        ThermalModel(NX, SUPER, **kwargs)


@pytest.mark.parametrize(
    ("start", "match"),
    [("warm", "'warm': allowed: cold, steady or a temperature"), (20.0, "must be in \\[ambient 25"),
     (105.0, "shutdown 105\\) C"), (float("nan"), "--thermal-start nan")],
)  # fmt: skip
def test_bad_thermal_start(start, match):
    with pytest.raises(EmuError, match=match):
        check_thermal_options(NX, None, None, 1.0, start)


def test_passive_runs_hotter_than_fan():
    fan, passive = (
        ThermalModel(NX, SUPER, cooling="fan"),
        ThermalModel(NX, SUPER, cooling="passive"),
    )
    assert passive.steady_state_c(20.0) > fan.steady_state_c(20.0)


def test_voltage_sits_at_the_floor_then_rises_linearly_to_the_top():
    """DVFS floor: up to gpu_v_floor_mhz a lower clock saves no voltage (dynamic power linear
    in f), above it V is linear in f to Vmax at the top (old: linear from the lowest step)."""
    ladder, floor, vmin = NX.gpu_clock_ladder_mhz, NX.power.gpu_v_floor_mhz, NX.power.v_min_frac
    assert ladder[0] < floor < ladder[-1]
    assert gpu_voltage_frac(NX, ladder[-1]) == 1.0
    assert gpu_voltage_frac(NX, ladder[0]) == gpu_voltage_frac(NX, floor) == vmin
    mid = (floor + ladder[-1]) / 2
    assert gpu_voltage_frac(NX, mid) == pytest.approx((1 + vmin) / 2)
    mode = NX.mode("25W")  # 408 MHz, below the floor: activity power proportional to the clock
    low = [gpu_dynamic_scales(NX, mode, f)[1] for f in (306, 408)]
    assert low[1] / low[0] == pytest.approx(408 / 306)
    assert cpu_core_power_w(NX, NX.cpu_max_mhz) == NX.power.cpu_core_active_w
    assert cpu_core_power_w(NX, 1497.6) < NX.power.cpu_core_active_w * 1497.6 / NX.cpu_max_mhz


def test_kernel_energy_matches_module_dynamic_power():
    """sum(energy_j) / busy time == module power above idle for the same activity."""
    k = gemm_kernel(2048, 4096, 4096)
    table = KernelTable([k])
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
    assert th.ambient_c - 1e-9 <= th.heatsink_c <= th.temp_c + 1e-9  # heat flows die -> sink
    assert th.temp_c <= th.steady_state_c(p) + 1e-9


def test_junction_to_heatsink_must_leave_room_for_the_heatsink(tmp_path):
    text = (PROFILES_DIR / "jetson-agx-orin-64gb.toml").read_text()
    old = "r_jh_c_per_w = { value = 0.4,"
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, "r_jh_c_per_w = { value = 1.0,"))  # = the fan's total
    with pytest.raises(EmuError, match=r"'thermal.r_jh_c_per_w'.*r_c_per_w.fan = 1.0"):
        load_profile(str(path))
