"""Packaging and import weight: a wheel works without the source tree, and torch is imported only
by commands that need it (``edgenav emulate --help``, an emulation that does not export)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "bitsandbytes", "peft", "transformers")
TINY_LLM = {"name": "tiny-llm", "model_type": "llama", "hidden_size": 64,
            "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4,
            "num_key_value_heads": 2, "vocab_size": 128, "max_position_embeddings": 64,
            "rms_norm_eps": 1e-5, "rope_theta": 10000.0, "tie_word_embeddings": False,
            "hidden_act": "silu"}  # fmt: skip


def run(argv: list[str], cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    out = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return out


def copy_tracked(dest: Path) -> None:
    """The work tree as git sees it (tracked and new files, links kept as links, nothing
    ignored), so no stale build folder leaks into the wheel."""
    listed = run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], ROOT)
    listed = listed.stdout.split("\0")
    for rel in filter(None, listed):
        src, dst = ROOT / rel, dest / rel
        if not src.exists() and not src.is_symlink():
            continue  # deleted in the work tree, not yet committed
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            dst.symlink_to(os.readlink(src))
        else:
            shutil.copy2(src, dst)


def mlp_graph(path: Path) -> None:
    from test_golden import mlp_onnx

    mlp_onnx(path)


def test_wheel_ships_profiles_and_emulates_without_the_source_tree(tmp_path):
    src = tmp_path / "src"
    copy_tracked(src)
    pip = [sys.executable, "-m", "pip"]
    run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), "."], src)
    (wheel,) = tmp_path.glob("edgenav_qe-*.whl")
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=False)
    python = env_dir / "bin" / "python"
    site = run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
               tmp_path).stdout.strip()  # fmt: skip
    # dependencies come from the test venv (a plain path entry: its editable-install hook, a
    # .pth file there, does not run, so edgenav and orin_emu can only come from the wheel)
    Path(site, "parent-deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    run([*pip, "--python", str(python), "install", "--no-deps", "--no-index", "-q", str(wheel)],
        tmp_path)  # fmt: skip
    work = tmp_path / "elsewhere"
    work.mkdir()
    mlp_graph(work / "model.onnx")
    env = {**os.environ, "ORIN_EMU_CACHE": str(tmp_path / "cache")}
    where = run([str(python), "-c", "import orin_emu; print(orin_emu.__file__)"], work, env)
    assert where.stdout.strip().startswith(site), where.stdout  # not the source tree
    out = run([str(env_dir / "bin" / "edgenav"), "emulate", "--onnx", "model.onnx", "--profile",
               "jetson-orin-nano-8gb", "--workload", "single-pass", "--steps", "5", "--json"],
              work, env)  # fmt: skip
    summary = json.loads(out.stdout)
    assert summary["latency_ms"]["mean"] > 0
    assert summary["inputs"]["profile"] == "jetson-orin-nano-8gb"
    shipped = Path(site, "orin_emu", "profiles")
    for toml in (ROOT / "profiles").glob("*.toml"):  # the package data is the source, unchanged
        assert (shipped / toml.name).read_bytes() == toml.read_bytes()


def heavy_modules(code: str, cwd: Path, env: dict | None = None) -> list[str]:
    probe = f"{code}\nimport sys\nprint(sorted({{m.split('.')[0] for m in sys.modules}}))"
    names = run([sys.executable, "-c", probe], cwd, env).stdout.strip().splitlines()[-1]
    return [m for m in HEAVY if f"'{m}'" in names]


HELP = """
from edgenav.cli import main
try:
    main(["emulate", "--help"])
except SystemExit:
    pass
"""


def test_emulate_help_imports_nothing_heavy(tmp_path):
    code = HELP
    assert heavy_modules(code, tmp_path) == []
    assert heavy_modules("import edgenav.model.variant_table", tmp_path) == []


@pytest.fixture
def cli_env(tmp_path):
    return {
        **os.environ,
        "EDGENAV_CACHE": str(tmp_path / "e"),
        "ORIN_EMU_CACHE": str(tmp_path / "o"),
    }


def emulate_code(*argv: str) -> str:
    return f"from edgenav.cli import main\nassert main({list(argv)!r}) == 0"


def test_emulation_that_does_not_export_imports_no_torch(tmp_path, cli_env):
    mlp_graph(tmp_path / "model.onnx")
    onnx_run = emulate_code("emulate", "--onnx", "model.onnx", "--profile", "jetson-orin-nano-8gb",
                            "--workload", "single-pass", "--steps", "3")  # fmt: skip
    assert heavy_modules(onnx_run, tmp_path, cli_env) == []
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY_LLM))
    arch_run = emulate_code(
        "emulate",
        "--arch",
        str(config),
        "--profile",
        "jetson-agx-orin-64gb",
        "--workload",
        "llm-decode",
        "--steps",
        "1",
        "--new-tokens",
        "3",
    )
    assert "torch" in heavy_modules(arch_run, tmp_path, cli_env)  # a cold cache exports
    assert heavy_modules(arch_run, tmp_path, cli_env) == []  # a warm one does not
