"""pytest plugin: latency and memory budgets for emulated Jetson runs, in a user's own tests.

Two ways in (the plugin loads through the ``pytest11`` entry point ``orin_budget``):

* the ``orin_emulate`` fixture: ``orin_emulate(model, profile=..., workload=..., **options)``
  returns the run's summary dict (the same object as ``edgenav emulate --json``);
* the marker ``@pytest.mark.orin_budget(model=..., p95_ms=50, profile="jetson-orin-nx-16gb")``:
  after the test body passes, the plugin emulates the run and fails the test with one line per
  exceeded budget.

The model is one keyword of ``orin_emu.sources.SOURCES``: ``model=`` a segment folder /
``manifest.json`` / ONNX file (or the marker's first argument), and, with edgenav installed,
``arch=`` a built-in architecture or HF config.json (with ``precision=``) or ``variant=`` an
EdgeNav variant (``scale=``); relative paths resolve against the test file's folder. A
``budgets*.toml`` file (schema: ``orin_emu.budgets``) becomes one test per ``[[budget]]``.
A breach, a model that does not fit in the module's memory, and a bad option each fail with one
line; a passing test records its figures with ``record_property`` (JUnit XML). Budgets:
``mean_ms``, ``p50_ms``, ``p95_ms``, ``p99_ms``, ``max_ms``, ``peak_memory_gb``,
``energy_mj_per_step`` (``orin_emu.budgets.BUDGET_KEYS``), each a finite number >= 0; other
keywords are emulator options: the fields of ``SimConfig`` and ``WorkloadOptions``
(``options()``), each checked against its field's type (``thermal="no"`` is not a bool,
``exit_layers=6`` not a tuple of ints) with an error that names the key; ``runtime``,
``precision`` and ``workload`` take the names in their registries (``orin_emu.runtime.RUNTIMES``,
``orin_emu.formats.FORMATS``, ``orin_emu.workload.WORKLOADS``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any

import pytest

from orin_emu import budgets as B
from orin_emu.errors import EmuError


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
    from orin_emu.sources import keywords, resolve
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
    sim = {k: _checked(k, v, sim_fields[k]) for k, v in given.items() if k in sim_fields}
    wl = {k: _checked(k, v, workload_fields[k]) for k, v in given.items() if k in workload_fields}
    cfg = SimConfig(profile=load_profile(profile), **sim)
    opts = WorkloadOptions(seed=cfg.seed, **wl)
    inputs = {"model": source.label, "profile": cfg.profile.name, "power_mode": cfg.mode.name,
              "workload": workload, "steps": opts.steps}  # fmt: skip
    return run_workload(_load(source.model), workload, opts, cfg, inputs=inputs).summary()


def budget_failures(summary: dict, budgets: dict[str, float]) -> list[str]:
    """The run's one-line failure (a breach or "does not fit"), or nothing."""
    line = B.failure(summary, budgets)
    return [line] if line else []


def check(item: pytest.Item, given: dict, base: Path) -> None:
    """Emulate ``given`` (budgets + options), fail ``item`` in one line or record its figures."""
    limits, options = B.split(given)
    summary = emulate_summary(base=base, **options)
    line = B.failure(summary, limits)
    if line:
        pytest.fail(f"orin_budget exceeded: {line}" if summary["memory"]["fits"] else line,
                    pytrace=False)  # fmt: skip
    item.user_properties.extend(B.properties(summary, limits))


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "orin_budget(model, p95_ms=..., profile=..., **options): fail the test when the "
        "emulated Jetson run exceeds a latency/memory/energy budget",
    )


@pytest.fixture
def orin_emulate(request):
    """``orin_emulate(model, profile=..., workload=..., **options) -> summary dict``; relative
    paths resolve against the test file's folder."""
    return functools.partial(emulate_summary, base=request.path.parent)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item):
    try:
        result = yield  # the test body raised: nothing to check
        marker = item.get_closest_marker("orin_budget")
        if marker is not None:
            given = dict(marker.kwargs)
            if marker.args:
                given["model"] = marker.args[0]
            check(item, given, item.path.parent)
        return result
    except EmuError as err:  # a mistyped option or model: one line, not a traceback
        pytest.fail(str(err), pytrace=False)


class BudgetItem(pytest.Item):
    def __init__(self, *, budget: B.Budget, **kwargs):
        super().__init__(**kwargs)
        self.budget = budget

    def runtest(self) -> None:
        try:
            check(self, self.budget.given | self.budget.limits, self.budget.base)
        except EmuError as err:
            pytest.fail(f"{self.path.name} [[budget]] {self.name}: {err}", pytrace=False)

    def reportinfo(self):
        return self.path, None, f"budget {self.name}"


class BudgetFile(pytest.File):
    def collect(self):
        try:
            entries = B.load(self.path)
        except EmuError as err:
            raise self.CollectError(str(err)) from None
        for budget in entries:
            yield BudgetItem.from_parent(self, name=budget.name, budget=budget)


def pytest_collect_file(file_path: Path, parent: pytest.Collector):
    """``budgets*.toml`` files: one test per ``[[budget]]`` entry."""
    if file_path.suffix == ".toml" and file_path.name.startswith("budgets"):
        return BudgetFile.from_parent(parent, path=file_path)
    return None
