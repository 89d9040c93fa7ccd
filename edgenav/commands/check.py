"""``edgenav check BUDGETS.toml``: the budgets file the pytest plugin runs as tests, checked
outside pytest (for CI systems that are not pytest), one table row per ``[[budget]]``.

Schema: ``orin_emu.budgets`` (``[[budget]]`` tables: the model as ``model=``, ``arch=`` or
``variant=``; ``profile``, ``power_mode``, ``workload``, emulator options; budgets ``p95_ms``,
``peak_memory_gb``, ``energy_mj_per_step``, ...). Exit status: 0 every budget holds, 1 some
budget is exceeded or a model does not fit in the module's memory, 2 bad input (a malformed
file, an unknown option or model).
"""

from __future__ import annotations

import argparse
import json

EXIT_BREACH = 1  # 2 is bad input (edgenav.cli)


def _row(budget, summary: dict, failure: str | None) -> dict:
    from orin_emu.budgets import measured

    verdict = "ok" if failure is None else "fail"
    if not summary["memory"]["fits"]:
        verdict = "does not fit"
    i = summary["inputs"]
    return {
        "name": budget.name,
        "model": i["model"],
        "profile": i["profile"],
        "power_mode": i["power_mode"],
        "workload": i["workload"],
        "figures": {
            k: {"budget": v, "emulated": measured(summary, k)} for k, v in budget.limits.items()
        },
        "verdict": verdict,
        "failure": failure,
    }


def _figure(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"  # None: not emulated, it does not fit


def _table(rows: list[dict]) -> str:
    head = ("name", "model", "profile", "mode", "workload", "emulated / budget", "verdict")
    body = [
        (
            r["name"],
            r["model"],
            r["profile"],
            r["power_mode"],
            r["workload"],
            "  ".join(
                f"{k} {_figure(f['emulated'])}/{f['budget']:g}" for k, f in r["figures"].items()
            ),
            r["verdict"],
        )  # fmt: skip
        for r in rows
    ]
    widths = [max(len(str(c)) for c in col) for col in zip(head, *body, strict=True)]
    return "\n".join("  ".join(str(c).ljust(w) for c, w in zip(line, widths, strict=True)).rstrip()
                     for line in (head, *body))  # fmt: skip


def _main(args: argparse.Namespace) -> int:
    import edgenav.emu_sources  # noqa: F401  (arch= and variant=, even without the entry point)
    from orin_emu.budgets import load, run

    rows = []
    for budget in load(args.budgets):
        summary, failure = run(budget)
        rows.append(_row(budget, summary, failure))
    print(json.dumps(rows) if args.json else _table(rows))
    return EXIT_BREACH if any(r["failure"] for r in rows) else 0


def register(sub) -> None:
    p = sub.add_parser(
        "check",
        help="check a budgets TOML file (latency/memory/energy) on emulated Jetsons",
        description="Check a budgets TOML file (the one the pytest plugin runs as tests) "
        "outside pytest: one table row per [[budget]] (schema: orin_emu.budgets).",
        epilog="example: edgenav check tests/budgets.toml   (exit 0 ok, 1 a breach, 2 bad input)",
    )
    p.add_argument("budgets", help="TOML file of [[budget]] tables (schema: orin_emu.budgets)")
    p.add_argument("--json", action="store_true", help="print one JSON list, a row per budget")
    p.set_defaults(func=_main)
