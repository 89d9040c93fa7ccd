"""pytest plugin: latency and memory budgets for emulated Jetson runs, in a user's own tests.

Two ways in (the plugin loads through the ``pytest11`` entry point ``orin_budget``):

* the ``orin_emulate`` fixture: ``orin_emulate(model, profile=..., workload=..., **options)``
  returns the run's summary dict (the same object as ``edgenav emulate --json``);
* the marker ``@pytest.mark.orin_budget(model=..., p95_ms=50, profile="jetson-orin-nx-16gb")``:
  after the test body passes, the plugin emulates the run and fails the test with one line per
  exceeded budget.

``model`` is a segment folder / ``manifest.json`` (``edgenav export`` writes one) or an ONNX
file. Budgets: ``mean_ms``, ``p50_ms``, ``p95_ms``, ``p99_ms``, ``max_ms``, ``peak_memory_gb``,
``energy_mj_per_step``, each a finite number >= 0; other keywords are emulator options: the
fields of ``SimConfig`` and ``WorkloadOptions`` (``options()``), each checked against its field's
type (``thermal="no"`` is not a bool, ``exit_layers=6`` not a tuple of ints) with an error that
names the key; ``runtime``, ``precision`` and ``workload`` take the names in their registries
(``orin_emu.runtime.RUNTIMES``, ``orin_emu.formats.FORMATS``, ``orin_emu.workload.WORKLOADS``).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import pytest

from orin_emu.errors import EmuError

LATENCY_BUDGETS = ("mean", "p50", "p95", "p99", "max")
OTHER_BUDGETS = ("peak_memory_gb", "energy_mj_per_step")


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
    model, *, profile: str = "jetson-agx-orin-64gb", workload: str = "nav-step", **given
) -> dict:
    """Emulate and return the summary dict; unknown option names are an EmuError."""
    from orin_emu.profile import load_profile
    from orin_emu.sim import SimConfig, run_workload
    from orin_emu.workload import WorkloadOptions

    sim_fields, workload_fields = _fields()
    unknown = set(given) - set(sim_fields) - set(workload_fields)
    if unknown:
        raise EmuError(
            f"orin_emulate: unknown option(s) {sorted(unknown)}; allowed: "
            f"{', '.join([*sim_fields, *workload_fields])}"
        )
    sim = {k: _checked(k, v, sim_fields[k]) for k, v in given.items() if k in sim_fields}
    wl = {k: _checked(k, v, workload_fields[k]) for k, v in given.items() if k in workload_fields}
    cfg = SimConfig(profile=load_profile(profile), **sim)
    opts = WorkloadOptions(seed=cfg.seed, **wl)
    return run_workload(_load(model), workload, opts, cfg).summary()


def budget_failures(summary: dict, budgets: dict[str, float]) -> list[str]:
    """One message per budget the run exceeds."""
    failures = []
    for key, limit in budgets.items():
        got = summary["latency_ms"][key[:-3]] if key.endswith("_ms") else summary[key]
        if got > limit:
            failures.append(f"{key}: emulated {got:.3f} > budget {limit}")
    return failures


def _budget(key: str, value: Any) -> float:
    if not _is(value, "float") or value < 0:
        raise EmuError(f"orin_budget: {key}={value!r} must be a finite number >= 0")
    return float(value)


def _split(kwargs: dict) -> tuple[dict, dict]:
    names = {f"{k}_ms" for k in LATENCY_BUDGETS} | set(OTHER_BUDGETS)
    budgets = {k: _budget(k, v) for k, v in kwargs.items() if k in names}
    if not budgets:
        raise EmuError(f"orin_budget: give at least one budget of {', '.join(sorted(names))}")
    return budgets, {k: v for k, v in kwargs.items() if k not in names}


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "orin_budget(model, p95_ms=..., profile=..., **options): fail the test when the "
        "emulated Jetson run exceeds a latency/memory/energy budget",
    )


@pytest.fixture
def orin_emulate():
    """``orin_emulate(model, profile=..., workload=..., **options) -> summary dict``."""
    return emulate_summary


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item):
    result = yield  # the test body raised: nothing to check
    marker = item.get_closest_marker("orin_budget")
    if marker is None:
        return result
    budgets, options = _split(dict(marker.kwargs))
    model = marker.args[0] if marker.args else options.pop("model", None)
    if model is None:
        raise EmuError("orin_budget: pass the model (segment folder, manifest or .onnx)")
    failures = budget_failures(emulate_summary(model, **options), budgets)
    if failures:
        pytest.fail("orin_budget exceeded: " + "; ".join(failures), pytrace=False)
    return result
