"""Latency / memory / energy budgets of emulated runs: checked by the pytest plugin (markers and
``budgets*.toml`` files) and by ``edgenav check`` with the same code, so both give one verdict.

A budgets file is TOML with one ``[[budget]]`` table per check::

    [[budget]]
    name = "qe-agx32"                  # optional: the test id (default: budget-<n>)
    variant = "edgenav-qe"             # the model: model= (path), arch= or variant= (+ scale=)
    profile = "jetson-agx-orin-32gb"   # default jetson-agx-orin-64gb
    power_mode = "MAXN"                # optional: the profile's default mode
    workload = "nav-step"              # default nav-step
    steps = 20                         # any emulator option (SimConfig / WorkloadOptions field)
    p95_ms = 120.0                     # budgets: mean/p50/p95/p99/max_ms, peak_memory_gb,
    peak_memory_gb = 7.0               #   energy_mj_per_step (at least one)
    note = "today's 101 ms + 15%"      # optional free text (where the numbers come from)

Relative paths (``model=``, an ``arch=`` config.json) resolve against the file's folder.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from orin_emu.errors import EmuError
from orin_emu.memory import no_fit_text

LATENCY_BUDGETS = ("mean", "p50", "p95", "p99", "max")
OTHER_BUDGETS = ("peak_memory_gb", "energy_mj_per_step")
BUDGET_KEYS = (*(f"{k}_ms" for k in LATENCY_BUDGETS), *OTHER_BUDGETS)
TEXT_KEYS = ("name", "note")  # a budgets-file entry's own keys, not passed to the emulator


@dataclass(frozen=True)
class Budget:
    """One check: its id, the emulator's keywords (model source included), the limits."""

    name: str
    given: dict
    limits: dict[str, float]
    base: Path


def options() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(simulator options, workload options): the configs' own fields, so none is missed."""
    sim, workload = _fields()
    return tuple(sim), tuple(workload)


def _fields() -> tuple[dict[str, str], dict[str, str]]:
    """Option name -> its field's annotation, for the simulator and the workload options."""
    from orin_emu.sim import SimConfig
    from orin_emu.workload import WorkloadOptions

    sim = {f.name: str(f.type) for f in dataclasses.fields(SimConfig) if f.name != "profile"}
    workload = {f.name: str(f.type) for f in dataclasses.fields(WorkloadOptions)}
    del workload["seed"]  # the simulator's seed drives both
    return sim, workload


def _is(value: Any, kind: str) -> bool:
    """Does ``value`` fit one alternative of a field annotation (``int``, ``tuple[int, ...]``)?"""
    if kind.startswith("tuple["):
        item = kind[len("tuple[") :].split(",")[0]
        return isinstance(value, list | tuple) and all(_is(v, item) for v in value)
    if kind == "None":
        return value is None
    if kind == "bool" or isinstance(value, bool):
        return kind == "bool" and isinstance(value, bool)
    if kind in ("int", "float"):
        number = isinstance(value, int) or (kind == "float" and isinstance(value, float))
        return number and math.isfinite(value)
    return type(value).__name__ == kind  # str, or a registry entry (Runtime, WeightFormat)


def _checked(name: str, value: Any, annotation: str) -> Any:
    if not any(_is(value, kind) for kind in annotation.replace(" ", "").split("|")):
        raise EmuError(f"orin_emulate: {name}={value!r} is not a {annotation}")
    return tuple(value) if isinstance(value, list) else value


def _load(model):
    if not isinstance(model, str | Path):
        return model  # already a SegmentedModel (or anything with its interface)
    from orin_emu.segments import SegmentedModel

    path = Path(model)
    return SegmentedModel.from_onnx(path) if path.suffix == ".onnx" else SegmentedModel.load(path)


def emulate_summary(
    model=None,
    *,
    profile: str = "jetson-agx-orin-64gb",
    workload: str = "nav-step",
    base: str | Path = ".",
    **given,
) -> dict:
    """Emulate and return the summary dict; a bad option is a one-line EmuError."""
    from orin_emu.profile import load_profile
    from orin_emu.sim import SimConfig, run_workload
    from orin_emu.sources import in_base, keywords, resolve
    from orin_emu.workload import WorkloadOptions

    if model is not None:
        given["model"] = model
    sim_fields, workload_fields = _fields()
    unknown = set(given) - set(sim_fields) - set(workload_fields) - set(keywords())
    if unknown:
        raise EmuError(
            f"orin_emulate: unknown option(s) {sorted(unknown)}; allowed: "
            f"{', '.join([*keywords(), *sim_fields, *workload_fields])}"
        )
    source, given = resolve(given, Path(base))
    given = source.options | given
    if str(profile).endswith(".toml"):  # a profile file, like the model, from the test's folder
        profile = str(in_base(profile, Path(base)))
    if isinstance(given.get("depth_trace"), str | Path):
        given["depth_trace"] = str(in_base(given["depth_trace"], Path(base)))
    sim = {k: _checked(k, v, sim_fields[k]) for k, v in given.items() if k in sim_fields}
    wl = {k: _checked(k, v, workload_fields[k]) for k, v in given.items() if k in workload_fields}
    cfg = SimConfig(profile=load_profile(profile), **sim)
    opts = WorkloadOptions(seed=cfg.seed, **wl)
    inputs = {"model": source.label, "profile": cfg.profile.name, "power_mode": cfg.mode.name,
              "workload": workload, "steps": opts.steps}  # fmt: skip
    return run_workload(_load(source.model), workload, opts, cfg, inputs=inputs).summary()


def run(budget: Budget) -> tuple[dict, str | None]:
    """Emulate one budget: (the run's summary, its one-line failure or None)."""
    summary = emulate_summary(base=budget.base, **budget.given)
    return summary, failure(summary, budget.limits)


def limit(key: str, value: Any) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or value < 0:
        raise EmuError(f"orin_budget: {key}={value!r} must be a finite number >= 0")
    return float(value)


def split(kwargs: dict) -> tuple[dict[str, float], dict]:
    """(budgets, everything else); at least one budget."""
    limits = {k: limit(k, v) for k, v in kwargs.items() if k in BUDGET_KEYS}
    if not limits:
        raise EmuError(f"orin_budget: give at least one budget of {', '.join(BUDGET_KEYS)}")
    return limits, {k: v for k, v in kwargs.items() if k not in BUDGET_KEYS}


def load(path: str | Path) -> list[Budget]:
    """The ``[[budget]]`` entries of a budgets file; a malformed one is a one-line EmuError."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as err:
        raise EmuError(f"{path}: {err.strerror or err}") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise EmuError(f"{path}: {err}") from None
    entries = raw.get("budget")
    if set(raw) - {"budget"} or not isinstance(entries, list) or not entries:
        raise EmuError(f"{path}: expected [[budget]] tables only (see orin_emu.budgets)")
    return [_entry(path, i, e) for i, e in enumerate(entries)]


def _entry(path: Path, i: int, entry: dict) -> Budget:
    name = entry.get("name", f"budget-{i}")
    try:
        limits, given = split({k: v for k, v in entry.items() if k not in TEXT_KEYS})
    except EmuError as err:
        raise EmuError(f"{path} [[budget]] {name}: {err}") from None
    return Budget(str(name), given, limits, path.parent)


def context(summary: dict) -> str:
    """Model, profile, power mode and workload of a run, for one-line messages."""
    i = summary["inputs"]
    return (
        f"model {i['model']}, profile {i['profile']}, power mode {i['power_mode']}, "
        f"workload {i['workload']}"
    )


def measured(summary: dict, key: str) -> float | None:
    """A budget's figure in a run's summary (None: not emulated, it does not fit)."""
    if key.endswith("_ms"):
        return summary.get("latency_ms", {}).get(key[:-3])
    return summary.get(key)


def failure(summary: dict, limits: dict[str, float]) -> str | None:
    """One line when the run does not fit in the module's memory (whatever the budgets) or
    breaks a budget."""
    mem = summary["memory"]
    if not mem["fits"]:
        return f"{no_fit_text(mem['peak_memory_gb'], mem['available_gb'])} ({context(summary)})"
    over = [
        f"{k}: emulated {measured(summary, k):.3f} > budget {v:g}"
        for k, v in limits.items()
        if measured(summary, k) > v
    ]
    return f"{'; '.join(over)} ({context(summary)})" if over else None


def properties(summary: dict, limits: dict[str, float]) -> list[tuple[str, Any]]:
    """The run's figures as (name, value) pairs, for JUnit XML properties and tables."""
    figures = [(k, round(measured(summary, k), 6)) for k in BUDGET_KEYS]
    figures += [(f"budget_{k}", v) for k, v in limits.items()]
    return figures + [(k, summary["inputs"][k]) for k in ("model", "profile", "power_mode")]
