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

import functools
from pathlib import Path

import pytest

from orin_emu import budgets as B
from orin_emu.budgets import emulate_summary, options  # noqa: F401  (the plugin's API)
from orin_emu.errors import EmuError


def budget_failures(summary: dict, budgets: dict[str, float]) -> list[str]:
    """The run's one-line failure (a breach or "does not fit"), or nothing."""
    line = B.failure(summary, budgets)
    return [line] if line else []


def check(item: pytest.Item, given: dict, base: Path) -> None:
    """Emulate ``given`` (budgets + options), fail ``item`` in one line or record its figures."""
    limits, rest = B.split(given)
    summary = emulate_summary(base=base, **rest)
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
    marker = item.get_closest_marker("orin_budget")
    ours = marker is not None or "orin_emulate" in getattr(item, "fixturenames", ())
    try:
        result = yield  # the test body raised: nothing to check
        if marker is not None:
            given = dict(marker.kwargs)
            if marker.args:
                given["model"] = marker.args[0]
            check(item, given, item.path.parent)
        return result
    except EmuError as err:  # a mistyped option or model: one line, not a traceback
        if not ours:
            raise  # another test's own EmuError keeps its traceback
        raise pytest.fail.Exception(str(err), pytrace=False) from None


class BudgetItem(pytest.Item):
    def __init__(self, *, budget: B.Budget, **kwargs):
        super().__init__(**kwargs)
        self.budget = budget

    def runtest(self) -> None:
        try:
            check(self, self.budget.given | self.budget.limits, self.budget.base)
        except EmuError as err:
            msg = f"{self.path.name} [[budget]] {self.name}: {err}"
            raise pytest.fail.Exception(msg, pytrace=False) from None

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
