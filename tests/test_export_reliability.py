"""`edgenav export` and the export cache under damage: the manifest is the one last write (so a
kill anywhere leaves a folder that is refused or complete, and a re-run gives the same bytes),
a damaged $EDGENAV_CACHE export is rebuilt with a warning, and a config's name stays a name."""

from __future__ import annotations

import dataclasses
import json
import os
import random
import signal
import time
from pathlib import Path

import pytest

from edgenav.arch.config import load_arch
from edgenav.cli import main
from orin_emu.errors import EmuError
from orin_emu.manifest import Manifest

PROFILE = ["--profile", "jetson-agx-orin-64gb"]


def tiny_lam():
    """The nano LAM cut to two decoder layers and one exit (seeded: the same weights each time)."""
    from edgenav.model.lam import build_lam

    cfg = load_arch("nano")
    text = dataclasses.replace(cfg.text, num_hidden_layers=2)
    return build_lam(dataclasses.replace(cfg, text=text), exit_layers=(1,))


def export_tiny(out: Path) -> Path:
    from edgenav.model.export import export_variant

    return export_variant("fp16", "nano", out, lam=tiny_lam())


def folder_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A clean export, the order of its writes (every atomic write ends in os.replace) and how
    long it took."""
    out = tmp_path_factory.mktemp("reference") / "tiny"
    landed, replace = [], os.replace
    mp = pytest.MonkeyPatch()
    mp.setattr(os, "replace", lambda src, dst: (replace(src, dst), landed.append(Path(dst).name)))
    start = time.monotonic()
    try:
        export_tiny(out)
    finally:
        mp.undo()
    return {"out": out, "writes": landed, "seconds": time.monotonic() - start}


def test_the_manifest_is_written_once_and_last_with_everything_in_it(reference):
    writes = reference["writes"]
    assert writes.count("manifest.json") == 1 and writes[-1] == "manifest.json", writes
    manifest, _ = Manifest.read(reference["out"])
    assert all(s.precision for s in manifest.segments) and "lam" in manifest.extra
    assert set(manifest.graphs) == {p.name for p in reference["out"].glob("*.onnx")}


def killed_export(out: Path, after_writes: int | None = None, delay: float = 0.0) -> None:
    """Fork a child that exports into ``out`` and dies by SIGKILL: right after its
    ``after_writes``-th write lands, or else after ``delay`` seconds (a random moment)."""
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        try:
            import torch

            # a forked child must not enter the parent's OpenMP pool: it can hang there forever
            torch.set_num_threads(1)
            replace, landed = os.replace, []

            def dying_replace(src, dst):
                replace(src, dst)
                landed.append(dst)
                if len(landed) == after_writes:
                    os.kill(os.getpid(), signal.SIGKILL)

            os.replace = dying_replace
            export_tiny(out)
        finally:
            os._exit(0)
    if after_writes is None:
        time.sleep(delay)
        os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 300
    while os.waitpid(pid, os.WNOHANG) == (0, 0):
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            pytest.fail(f"the export child (after {after_writes} writes) hung for 300 s")
        time.sleep(0.05)


def test_kill_anywhere_then_rerun_gives_the_same_bytes(reference, tmp_path):
    """Killed after the first write, at a random moment, and with all but the last write
    landed (the old exporter's manifest-then-rewrite window): each time the folder is refused
    or complete, and a re-run over what the kills left gives the clean export's bytes."""
    out, writes = tmp_path / "tiny", len(reference["writes"])
    delay = random.uniform(0.1, 0.9) * reference["seconds"]
    for after in (1, None, writes - 1):
        killed_export(out, after, delay)  # each re-runs over what the last kill left
        try:
            manifest, _ = Manifest.read(out)
        except EmuError as err:  # refused: what a kill leaves before the last write
            assert "manifest not found" in str(err), (after, delay, err)
        else:  # or it had finished, with everything in the manifest
            assert after is None and "lam" in manifest.extra, (after, delay, manifest.extra)
    export_tiny(out)
    assert folder_bytes(out) == folder_bytes(reference["out"]), delay


@pytest.fixture
def tiny_arch(tmp_path, monkeypatch, tiny_vla):
    cache = tmp_path / "deep" / "er" / "cache"
    monkeypatch.setenv("EDGENAV_CACHE", str(cache))
    monkeypatch.setenv("ORIN_EMU_CACHE", str(tmp_path / "orin"))
    config = tmp_path / "tiny.json"
    # a name is not a path: the export folder must stay in the cache
    config.write_text(json.dumps({**tiny_vla, "name": "../../outside"}))
    argv = ["emulate", "--arch", str(config), *PROFILE, "--workload", "nav-step",
            "--exit-layers", "1", "--exit-probs", "0.5", "--steps", "5", "--json"]  # fmt: skip
    return {"argv": argv, "cache": cache, "tmp": tmp_path}


def test_a_config_name_cannot_put_the_export_outside_the_cache(tiny_arch, capsys):
    assert main(tiny_arch["argv"]) == 0
    (folder,) = (tiny_arch["cache"] / "segments").iterdir()
    assert folder.name.startswith("_.._outside-") and (folder / "manifest.json").is_file()
    assert not any(p.name.startswith("outside") for p in tiny_arch["tmp"].rglob("*"))


DAMAGE = {
    "truncated-graph": ("decoder.onnx", lambda b: b[: len(b) // 2]),
    "garbage-manifest": ("manifest.json", lambda b: b"\xff\x00 not json"),
    "garbage-key": (".export-key", lambda b: b"\xff\xfe\x00"),
}


def test_a_damaged_cached_export_is_rebuilt_with_one_warning(tiny_arch, capsys):
    assert main(tiny_arch["argv"]) == 0
    fresh = capsys.readouterr().out
    (folder,) = (tiny_arch["cache"] / "segments").iterdir()
    for name, (file, damage) in DAMAGE.items():
        target = folder / file
        target.write_bytes(damage(target.read_bytes()))
        assert main(tiny_arch["argv"]) == 0, name
        out, err = capsys.readouterr()
        assert out == fresh, name
        assert err.count("\n") == 1 and "cached export ($EDGENAV_CACHE)" in err, (name, err)
        assert str(folder) in err and "exporting it again" in err, (name, err)
        assert main(tiny_arch["argv"]) == 0 and capsys.readouterr().err == "", name  # repaired


@pytest.mark.parametrize("cache", ["a-file", "/proc/edgenav-cache"])
def test_a_cache_that_is_a_file_or_unwritable_is_one_line(tiny_arch, monkeypatch, capsys, cache):
    if cache == "a-file":
        cache = tiny_arch["tmp"] / "a-file"
        cache.write_text("not a folder")
    monkeypatch.setenv("EDGENAV_CACHE", str(cache))
    assert main(tiny_arch["argv"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"$EDGENAV_CACHE={cache}" in err, err


def test_export_to_a_bad_out_is_one_line_before_any_work(tmp_path, capsys):
    taken = tmp_path / "taken"
    taken.write_text("mine")
    for out, why in ((taken, "not a folder"), (Path("/proc/edgenav-export"), "/proc")):
        assert main(["export", "--variant", "fp16", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"--out {out}" in err and why in err, err
    assert taken.read_text() == "mine"


# bitsandbytes logs its kernels-community line on AVX512-BF16 CPUs only: pretend to be one.
AVX512_BF16 = """
import importlib.abc, importlib.util, sys
sys.modules["kernels"] = None  # the hub kernel cannot load (offline, or not installed)

class ReportBF16(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != "bitsandbytes.functional":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        run = spec.loader.exec_module

        def exec_module(module):
            run(module)
            module.has_avx512bf16 = lambda: True

        spec.loader.exec_module = exec_module
        return spec

sys.meta_path.insert(0, ReportBF16())
from edgenav.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_the_harmless_bitsandbytes_line_is_not_printed(tmp_path):
    import subprocess
    import sys

    argv = ["export", "--variant", "edgenav-qe", "--out", str(tmp_path / "x"),
            "--checkpoint", str(tmp_path / "missing.safetensors")]  # fmt: skip
    done = subprocess.run([sys.executable, "-c", AVX512_BF16, *argv], stderr=subprocess.PIPE,
                          text=True, timeout=600)  # fmt: skip
    assert done.returncode == 2
    assert done.stderr == f"edgenav: error: checkpoint {argv[-1]} does not exist\n", done.stderr


def test_under_debug_the_bitsandbytes_line_is_said_once(capsys, caplog):
    import logging

    from edgenav.cli import _show_debug
    from edgenav.quant.bnb_notice import BNB_LOGGER, HARMLESS

    with _show_debug(True):
        logging.getLogger(BNB_LOGGER).warning("%s: offline. Please make sure ...", HARMLESS)
        logging.getLogger(BNB_LOGGER).warning("something else")
    lines = capsys.readouterr().err.splitlines()
    assert [x.split(" because")[0] for x in lines] == [
        "edgenav: debug: bitsandbytes uses its plain CPU 4-bit kernel (same results)"
    ]
    kept = [r.getMessage() for r in caplog.records if r.name == BNB_LOGGER]
    assert kept == ["something else"]  # only the known line is filtered
