"""`edgenav check BUDGETS.toml`: the plugin's budgets file outside pytest, with exit statuses
0 (every budget holds), 1 (a breach or a model that does not fit), 2 (bad input)."""

import json

from edgenav.cli import main

ENTRY = """
[[budget]]
name = "{name}"
arch = "{arch}"
precision = "{precision}"
profile = "jetson-orin-nano-8gb"
workload = "{workload}"
steps = 2
new_tokens = 2
p95_ms = {p95}
"""


def budgets(tmp_path, *entries: dict) -> str:
    defaults = {"arch": "nano", "precision": "nf4", "workload": "nav-step", "p95": 10_000}
    path = tmp_path / "budgets.toml"
    path.write_text("".join(ENTRY.format(**(defaults | e)) for e in entries))
    return str(path)


def test_every_budget_holds_exit_0_and_a_table(tmp_path, capsys):
    assert main(["check", budgets(tmp_path, {"name": "roomy"})]) == 0
    head, row = capsys.readouterr().out.splitlines()
    assert head.split()[:5] == ["name", "model", "profile", "mode", "workload"]
    assert row.split()[:5] == ["roomy", "nano", "jetson-orin-nano-8gb", "MAXN_SUPER", "nav-step"]
    assert row.endswith("ok") and "p95_ms" in row


def test_a_breach_or_no_fit_exits_1(tmp_path, capsys):
    """llama-2-70b in FP16 (138 GB of weights) cannot fit in the Orin Nano's 8 GB."""
    path = budgets(
        tmp_path,
        {"name": "roomy"},
        {"name": "tight", "p95": 0.001},
        {"name": "huge", "arch": "llama-2-70b", "precision": "fp16", "workload": "llm-decode"},
    )
    assert main(["check", path, "--json"]) == 1
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert [rows[n]["verdict"] for n in ("roomy", "tight", "huge")] == [
        "ok",
        "fail",
        "does not fit",
    ]
    assert rows["tight"]["failure"].startswith("p95_ms: emulated ")
    assert rows["tight"]["figures"]["p95_ms"]["budget"] == 0.001
    assert rows["huge"]["failure"].startswith("does not fit: needs ")
    assert rows["huge"]["figures"]["p95_ms"]["emulated"] is None  # not emulated


def test_bad_input_exits_2_in_one_line(tmp_path, capsys):
    broken = tmp_path / "broken.toml"
    cases = {
        "[[budget]]\narch = 'nano'\n": "give at least one budget of",
        "[[budget]]\narch = 'nano'\np95_ms = 1\nstpes = 2\n": "unknown option(s) ['stpes']",
        "[[budget]]\narch = 'nano'\np95_ms = 'fast'\n": "p95_ms='fast' must be",
        "[budget]\narch = 'nano'\n": "expected [[budget]] tables only",
        "[[budget]\n": str(broken),
    }
    for text, match in cases.items():
        broken.write_text(text)
        assert main(["check", str(broken)]) == 2
        err = capsys.readouterr().err
        assert match in err and err.count("\n") == 1, err
    assert main(["check", str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml" in capsys.readouterr().err


def test_the_project_budgets_cover_every_shipped_variant():
    """tests/budgets.toml (run by the plugin as tests) holds each variant on AGX Orin 32GB."""
    from pathlib import Path

    from edgenav.model.variant_table import VARIANTS
    from orin_emu.budgets import load

    entries = load(Path(__file__).with_name("budgets.toml"))
    assert sorted(b.given["variant"] for b in entries) == sorted(VARIANTS)
    assert {b.given["profile"] for b in entries} == {"jetson-agx-orin-32gb"}
    assert all(set(b.limits) == {"p95_ms", "peak_memory_gb"} for b in entries)
