"""The README's `edgenav env` lines work as written: render takes a plain index (ids look like
``test-cluttered-000:3``) and bench reads the folder `env generate --out` just wrote."""

import json
import re
import shlex
from pathlib import Path

import pytest

from edgenav.cli import main

README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("readme-env")
    argv = ["env", "generate", "--out", str(out), "--families", "cluttered", "--scenes", "test=1"]
    assert main([*argv, "--episodes", "4", "--seed", "3"]) == 0
    return out


def _readme_env_lines() -> dict[str, list[str]]:
    lines = [
        shlex.split(m, comments=True)
        for m in re.findall(r"^edgenav env .*$", README.read_text(), re.M)
    ]
    return {argv[2]: argv for argv in lines}


def test_readme_bench_and_render_read_the_generated_folder():
    """Old README: bench/render had no --data, so they used the cached default dataset."""
    lines = _readme_env_lines()
    out = lines["generate"][lines["generate"].index("--out") + 1]
    for cmd in ("bench", "render"):
        argv = lines[cmd]
        flag = next(f for f in ("--data", "--dataset") if f in argv)
        assert argv[argv.index(flag) + 1] == out


def test_render_takes_a_plain_index(data, tmp_path, capsys):
    """Old code: `--episode 3` was looked up as an id and failed."""
    out = tmp_path / "ep3.gif"
    assert main(["env", "render", "--data", str(data), "--episode", "3", "--out", str(out)]) == 0
    assert out.is_file() and out.with_suffix(".png").is_file()


def test_bad_episode_names_the_id_format(data, capsys):
    assert main(["env", "render", "--data", str(data), "--episode", "ep-3", "--out", "x.gif"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "index 0..3" in err and "'test-cluttered-000:0'" in err
    assert main(["env", "render", "--data", str(data), "--episode", "9", "--out", "x.gif"]) == 2
    assert "has 4 episodes" in capsys.readouterr().err


def test_bench_dataset_option_reads_that_folder(data, capsys):
    argv = ["env", "bench", "--dataset", str(data), "--episodes", "1", "--json"]
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["data"] == str(data)
