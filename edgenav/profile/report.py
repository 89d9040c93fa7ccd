"""report.md and a self-contained report.html (images embedded as base64) from the same blocks.

A report is a list of sections, each a list of blocks: ``("p", text)``, ``("table", headers,
rows)``, ``("img", path, caption)`` or ``("pre", text)``. Every report ends with the run's
configuration, package versions and git revision, so a number can be traced to what made it.
"""

from __future__ import annotations

import base64
import html
import platform
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

PACKAGES = (
    "edgenav-qe",
    "torch",
    "numpy",
    "scipy",
    "pandas",
    "pyarrow",
    "simpy",
    "onnx",
    "onnxruntime",
    "bitsandbytes",
    "peft",
    "matplotlib",
    "dask",
    "distributed",
)
REPO = Path(__file__).resolve().parents[2]


def git_revision() -> str:
    try:
        rev = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            [
                "git",
                "-C",
                str(REPO),
                "status",
                "--porcelain",
                "--untracked-files=no",
                "--",
                "edgenav",
                "orin_emu",
            ],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown (not a git checkout)"
    return rev + (" (with uncommitted changes)" if dirty.strip() else "")


def environment() -> dict:
    def ver(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "not installed"

    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "git": git_revision(),
        "packages": {p: ver(p) for p in PACKAGES},
    }


def fmt(x, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{digits}g}" if abs(x) >= 1e4 or (x and abs(x) < 1e-3) else f"{x:.{digits}f}"
    return str(x)


def _md_table(headers, rows) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _html_table(headers, rows) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(fmt(c))}</td>" for c in r) + "</tr>" for r in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def _md_block(block, root: Path) -> str:
    kind = block[0]
    if kind == "p":
        return block[1]
    if kind == "table":
        return _md_table(block[1], block[2])
    if kind == "img":
        return f"![{block[2]}]({Path(block[1]).relative_to(root)})"
    return "```\n" + block[1] + "\n```"


def _html_block(block) -> str:
    kind = block[0]
    if kind == "p":
        return f"<p>{html.escape(block[1])}</p>"
    if kind == "table":
        return _html_table(block[1], block[2])
    if kind == "img":
        data = base64.b64encode(Path(block[1]).read_bytes()).decode()
        cap = html.escape(block[2])
        return f'<figure><img alt="{cap}" src="data:image/png;base64,{data}"><figcaption>{cap}</figcaption></figure>'  # noqa: E501
    return f"<pre>{html.escape(block[1])}</pre>"


STYLE = (
    "body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}"
    "table{border-collapse:collapse;font-size:0.85em;margin:0.5em 0}"
    "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}"
    "img{max-width:100%}pre{background:#f4f4f4;padding:0.5em;overflow-x:auto}"
)


def write_report(store, title: str, sections: list[tuple[str, list]], config: dict) -> Path:
    """report.md and report.html in the store's folder; returns the html path."""
    import json

    env = environment()
    tail = [
        ("pre", json.dumps(config, indent=2, sort_keys=True, default=str)),
        ("pre", json.dumps(env, indent=2)),
    ]
    sections = [*sections, ("Configuration, packages and revision", tail)]
    md = [f"# {title}"]
    page = [f"<h1>{html.escape(title)}</h1>"]
    for heading, blocks in sections:
        md.append(f"## {heading}")
        page.append(f"<h2>{html.escape(heading)}</h2>")
        md += [_md_block(b, store.root) for b in blocks]
        page += [_html_block(b) for b in blocks]
    store.write_text("report.md", "\n\n".join(md) + "\n")
    doc = (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
        f"</title><style>{STYLE}</style></head><body>{''.join(page)}</body></html>"
    )
    return store.write_text("report.html", doc)
