"""Module power from activity, and a two-node RC thermal model with a step_wise DVFS governor.

Power model (parameters in the profile's [power] table, fitted ones in gpu_efficiency.json):
  P = static + gpu_idle
      + gpu_busy * gpu_active_w_per_sm * sm_online * (f / f_top) * v^2   (clock tree, SM issue)
      + sum_dtype FLOPs/s * pJ/FLOP * v^2 + DRAM bytes/s * pJ/byte
      + busy CPU cores * cpu_core_active_w * (f_cpu / f_cpu_top) * v_cpu^2
Dynamic energy per operation ~ C V^2. The GPU's v = V/Vmax follows a DVFS curve with a floor:
the rail sits at v_min_frac up to gpu_v_floor_mhz (below it a lower clock saves no voltage, so
power is linear in f), then V rises linearly in f to Vmax at the module's top clock, as the
calibration points read it (each fitted at its module's top clock). Voltage tables are not
published: the floor clock and v_min_frac are assumptions (profiles' [power] sources).
The CPU's v is linear in f across the profile's CPU caps (same v_min_frac).

Thermal model: two nodes in series, a fast die (junction) on a slow heatsink/module,
  C_die dTj/dt = P - (Tj - Th) / R_jh
  C_hs  dTh/dt = (Tj - Th) / R_jh - (Th - ambient) / R_ha,    R_jh + R_ha = R (fitted, by cooling)
([thermal] c_die_j_per_c, c_j_per_c, r_jh_c_per_w, r_c_per_w[cooling]),
integrated exactly over each interval of constant power (Sylvester's formula for the 2x2
matrix exponential). The die node is what lets throttling settle: a clock step changes Tj by
about dP * R_jh within a second, while the heatsink drifts over minutes.
Governor (Linux thermal step_wise): every dvfs_interval_ms, above trip_c with Tj not falling
since the last poll -> one ladder step down; below release_c -> one step up (never above the
clock cap); otherwise hold.

Thermal start (``THERMAL_STARTS``, or a temperature in C): "cold" puts both nodes at ambient;
a temperature puts both there (a module already warm, the governor at the cap); "steady" is the
state a long run converges to, the fixed point of power -> temperature -> clock: the highest
ladder step at or below the cap whose steady junction temperature (ambient + P(f) * R) does not
pass trip_c, both nodes at that step's steady temperatures. The heatsink's time constant is
minutes, so without it a run of a few thousand steps never reaches the throttled state.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from orin_emu.errors import EmuError
from orin_emu.profile import AMBIENT_C, PowerMode, Profile


def _voltage_frac(f: float, f_lo: float, f_hi: float, v_min: float) -> float:
    if f_hi <= f_lo:
        return 1.0
    x = min(max((f - f_lo) / (f_hi - f_lo), 0.0), 1.0)
    return v_min + (1.0 - v_min) * x


def gpu_voltage_frac(profile: Profile, clock_mhz: float) -> float:
    """V/Vmax of the GPU rail at a clock: the floor up to gpu_v_floor_mhz, then linear in f to
    Vmax at the device's top clock."""
    pw, top = profile.power, profile.gpu_clock_ladder_mhz[-1]
    return _voltage_frac(clock_mhz, pw.gpu_v_floor_mhz, top, pw.v_min_frac)


def gpu_dynamic_scales(profile: Profile, mode: PowerMode, clock_mhz: float) -> tuple[float, float]:
    """(V^2 factor on energy per FLOP, SM activity power in W while a kernel is resident):
    the one home of the GPU dynamic-power formula, for rail power and per-kernel energy."""
    v2 = gpu_voltage_frac(profile, clock_mhz) ** 2
    f_rel = clock_mhz / profile.gpu_clock_ladder_mhz[-1]
    return v2, profile.power.gpu_active_w_per_sm * mode.sm_online * f_rel * v2


def cpu_core_power_w(profile: Profile, cpu_mhz: float) -> float:
    """One busy A78AE core at a clock (cpu_core_active_w is at the device's top CPU clock)."""
    f_hi = profile.cpu_max_mhz
    v = _voltage_frac(cpu_mhz, profile.cpu_min_mhz, f_hi, profile.power.v_min_frac)
    return profile.power.cpu_core_active_w * (cpu_mhz / f_hi) * v * v


@dataclass(frozen=True)
class Activity:
    """What the module is doing, averaged over an interval."""

    gpu_busy: float = 0.0  # fraction of the interval a kernel is resident
    flops_per_s: Mapping[str, float] = field(default_factory=dict)  # by pipe: fp16 | int8 | fp32
    dram_bytes_per_s: float = 0.0  # GPU and CPU traffic together (unified memory)
    cpu_cores_busy: float = 0.0  # busy cores, may be fractional


def gpu_rail_power_w(profile: Profile, mode: PowerMode, clock_mhz: float, act: Activity) -> float:
    """GPU idle + clock-tree + math power (the part a GPU rail sensor sees)."""
    pw = profile.power
    v2, active_w = gpu_dynamic_scales(profile, mode, clock_mhz)
    pj = {"fp16": pw.pj_per_flop_fp16, "int8": pw.pj_per_flop_int8, "fp32": pw.pj_per_flop_fp32}
    unknown = set(act.flops_per_s) - set(pj)
    if unknown:
        raise EmuError(f"activity: unknown FLOP pipe {sorted(unknown)}; allowed: {', '.join(pj)}")
    math_w = sum(rate * pj[d] for d, rate in act.flops_per_s.items()) * 1e-12 * v2
    return pw.gpu_idle_w + act.gpu_busy * active_w + math_w


def cpu_rail_power_w(profile: Profile, mode: PowerMode, act: Activity) -> float:
    busy = min(act.cpu_cores_busy, mode.cpu_cores_online)
    return busy * cpu_core_power_w(profile, mode.cpu_max_mhz)


def module_power_w(profile: Profile, mode: PowerMode, clock_mhz: float, act: Activity) -> float:
    """Total module power for an activity at a GPU clock (CPU at the mode's cap)."""
    dram_w = act.dram_bytes_per_s * profile.power.pj_per_dram_byte * 1e-12
    return (
        profile.power.static_w
        + gpu_rail_power_w(profile, mode, clock_mhz, act)
        + cpu_rail_power_w(profile, mode, act)
        + dram_w
    )


@dataclass(frozen=True)
class TwoNodeRC:
    """Exact propagator of the die/heatsink network: deviations from steady state decay as
    exp(A h) = e^(l1 h) M1 + e^(l2 h) M2 (A's eigenvalues l1, l2 are real, negative, distinct)."""

    r_total: float  # junction to ambient
    r_ha: float  # heatsink to ambient
    rates: tuple[float, float]  # l1 (fast), l2 (slow), 1/s
    m1: tuple[float, float, float, float]  # row-major 2x2
    m2: tuple[float, float, float, float]

    @classmethod
    def build(cls, c_die: float, c_hs: float, r_jh: float, r_total: float) -> TwoNodeRC:
        r_ha = r_total - r_jh
        a, c, d = 1 / (c_die * r_jh), 1 / (c_hs * r_jh), 1 / (c_hs * r_ha)
        mat = (-a, a, c, -(c + d))
        tr, det = -(a + c + d), a * d
        fast = (tr - math.sqrt(tr * tr - 4 * det)) / 2  # disc = (a-d)^2 + c^2 + 2c(a+d) > 0
        slow = det / fast  # l1 * l2 = det, without cancellation
        eye = (1.0, 0.0, 0.0, 1.0)

        def proj(lam: float, other: float) -> tuple[float, float, float, float]:
            return tuple((m - other * i) / (lam - other) for m, i in zip(mat, eye, strict=True))

        return cls(r_total, r_ha, (fast, slow), proj(fast, slow), proj(slow, fast))

    @property
    def time_constants_s(self) -> tuple[float, float]:
        return -1 / self.rates[0], -1 / self.rates[1]

    def advance(self, rj: float, rh: float, h: float, power_w: float) -> tuple[float, float]:
        """Rises above ambient (junction, heatsink) after h seconds at constant power."""
        dj, dh = rj - power_w * self.r_total, rh - power_w * self.r_ha
        e1, e2 = math.exp(self.rates[0] * h), math.exp(self.rates[1] * h)
        (a1, b1, c1, d1), (a2, b2, c2, d2) = self.m1, self.m2
        return (
            power_w * self.r_total + (e1 * a1 + e2 * a2) * dj + (e1 * b1 + e2 * b2) * dh,
            power_w * self.r_ha + (e1 * c1 + e2 * c2) * dj + (e1 * d1 + e2 * d2) * dh,
        )


CLOCK_CAP = (0.05, 1.0)  # a fixed cap below 5% of the top clock is no sensible experiment
THERMAL_STARTS = ("cold", "steady")  # or a start temperature in C (see the module docstring)


def check_thermal_options(
    profile: Profile,
    ambient_c: float | None,
    cooling: str | None,
    clock_cap: float,
    thermal_start: str | float = "cold",
) -> tuple[float, str]:
    """(ambient C, cooling) after the defaults; the one check of these options, shared by the
    simulator's config and the thermal model. One-line EmuError naming the flag."""
    th = profile.thermal
    ambient = th.ambient_c if ambient_c is None else float(ambient_c)
    if not AMBIENT_C[0] <= ambient <= AMBIENT_C[1]:  # also rejects NaN
        raise EmuError(
            f"--ambient-c {ambient_c}: must be in [{AMBIENT_C[0]:g}, {AMBIENT_C[1]:g}] C"
        )
    if isinstance(thermal_start, str):
        if thermal_start not in THERMAL_STARTS:
            raise EmuError(
                f"--thermal-start {thermal_start!r}: allowed: {', '.join(THERMAL_STARTS)} or a "
                "temperature in C"
            )
    elif not ambient <= thermal_start < th.shutdown_c:  # also rejects NaN
        raise EmuError(
            f"--thermal-start {thermal_start}: a start temperature must be in [ambient "
            f"{ambient:g}, shutdown {th.shutdown_c:g}) C"
        )
    cooling = th.default_cooling if cooling is None else cooling
    if cooling not in th.r_c_per_w:
        raise EmuError(
            f"--cooling {cooling!r}: unknown for {profile.name}; allowed: {', '.join(th.r_c_per_w)}"
        )
    if not CLOCK_CAP[0] <= clock_cap <= CLOCK_CAP[1]:
        raise EmuError(f"--clock-cap {clock_cap}: must be in [{CLOCK_CAP[0]}, {CLOCK_CAP[1]}]")
    return ambient, cooling


class ThermalModel:
    """Junction and heatsink temperatures and the GPU clock the DVFS governor allows.

    Cheap and deterministic: called every governor interval of the emulation.
    """

    def __init__(
        self,
        profile: Profile,
        mode: PowerMode,
        *,
        ambient_c: float | None = None,
        cooling: str | None = None,
        clock_cap: float = 1.0,
        enabled: bool = True,
    ):
        th = profile.thermal
        self.ambient_c, self.cooling = check_thermal_options(profile, ambient_c, cooling, clock_cap)
        self.params = th
        self.enabled = enabled
        self.ladder = mode.gpu_clock_steps_mhz
        self.cap_level = mode.cap_level(clock_cap)
        self.level = self.cap_level
        self.r = th.r_c_per_w[self.cooling]  # junction to ambient
        self.rc = TwoNodeRC.build(th.c_die_j_per_c, th.c_j_per_c, th.r_jh_c_per_w, self.r)
        self.interval_s = th.dvfs_interval_ms * 1e-3
        self.temp_c = self.ambient_c  # junction (what the thermal zone reads)
        self.heatsink_c = self.ambient_c
        self.time_s = 0.0
        self.shutdown = False  # junction reached shutdown_c: the device would power off
        self._since_tick = 0.0
        self._last_poll_c = self.temp_c

    @property
    def clock_mhz(self) -> float:
        return self.ladder[self.level]

    @property
    def throttled(self) -> bool:
        return self.level < self.cap_level

    def steady_state_c(self, power_w: float) -> float:
        return self.ambient_c + power_w * self.r

    def start(self, how: str | float, power_at: Callable[[float], float]) -> None:
        """Set the state a run starts in (see the module docstring); ``power_at(clock_mhz)`` is
        the workload's mean module power at a GPU clock (only "steady" asks for it)."""
        if how == "cold":
            return
        if how != "steady":
            self._set(float(how), float(how))
            return
        level = self.cap_level
        while level > 0 and self.steady_state_c(power_at(self.ladder[level])) > self.params.trip_c:
            level -= 1  # the governor steps down until the steady temperature holds below trip
        watts = power_at(self.ladder[level])
        self.level = level
        self._set(self.steady_state_c(watts), self.ambient_c + watts * self.rc.r_ha)

    def _set(self, junction_c: float, heatsink_c: float) -> None:
        self.temp_c, self.heatsink_c, self._last_poll_c = junction_c, heatsink_c, junction_c

    def step(self, dt_s: float, power_w: float) -> None:
        """Advance dt_s seconds at constant module power, letting the governor act on its ticks."""
        if not (dt_s >= 0.0 and math.isfinite(dt_s)) or not math.isfinite(power_w):
            raise EmuError(f"thermal step: need finite dt_s >= 0 and power, got {dt_s}, {power_w}")
        self.time_s += dt_s
        if not self.enabled:
            self._advance(dt_s, power_w)
            return
        while dt_s > 0.0:
            h = min(dt_s, self.interval_s - self._since_tick)
            self._advance(h, power_w)
            dt_s -= h
            self._since_tick += h
            if self._since_tick >= self.interval_s * (1 - 1e-9):
                self._since_tick = 0.0
                self._govern()

    def _advance(self, h: float, power_w: float) -> None:
        amb = self.ambient_c
        rise_j, rise_h = self.rc.advance(self.temp_c - amb, self.heatsink_c - amb, h, power_w)
        self.temp_c, self.heatsink_c = amb + rise_j, amb + rise_h

    def _govern(self) -> None:
        th, t = self.params, self.temp_c
        not_falling, self._last_poll_c = t >= self._last_poll_c, t
        if t >= th.shutdown_c:
            self.shutdown, self.level = True, 0
        elif t > th.trip_c and not_falling and self.level > 0:
            self.level -= 1
        elif t < th.release_c and self.level < self.cap_level:
            self.level += 1
