"""`edgenav env generate|bench|render` end to end, and bad input -> one line, exit 2."""

import json
import subprocess
import sys

import imageio.v2 as imageio
import pytest

from edgenav.cli import main

BENCH_KEYS = {"success_rate", "spl", "soft_spl", "steps_per_s", "render_ms_mean", "episodes"}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli-data")
    argv = ["env", "generate", "--out", str(out), "--families", "cluttered"]
    assert main([*argv, "--scenes", "test=1", "--episodes", "4", "--seed", "2"]) == 0
    assert (out / "test.json.gz").is_file() and list((out / "scenes").glob("*.npz"))
    return out


def run(argv):
    """Exit status of the CLI (argparse errors exit through SystemExit)."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


def bench(data, *extra):
    return ["env", "bench", "--data", str(data), "--json", *extra]


def test_bench_json_keys_and_determinism(data, capsys):
    assert main(bench(data, "--agent", "oracle", "--episodes", "2", "--seed", "1")) == 0
    first = json.loads(capsys.readouterr().out)
    assert BENCH_KEYS <= set(first) and first["episodes"] == 2
    assert first["success_rate"] == 1.0 and first["spl"] > 0.8
    assert main(bench(data, "--agent", "oracle", "--episodes", "2", "--seed", "1")) == 0
    again = json.loads(capsys.readouterr().out)
    assert {k: again[k] for k in ("spl", "soft_spl", "steps")} == {
        k: first[k] for k in ("spl", "soft_spl", "steps")
    }
    assert main(bench(data, "--agent", "random", "--episodes", "4")) == 0
    rand = json.loads(capsys.readouterr().out)
    assert rand["success_rate"] == 0.0


def test_render_writes_map_png_and_gif(data, tmp_path, capsys):
    assert main(bench(data, "--agent", "random", "--episodes", "1")) == 0
    capsys.readouterr()
    from edgenav.env.episodes import EpisodeDataset

    ep = EpisodeDataset(data / "test.json.gz").episodes[0].episode_id
    out = tmp_path / "viz" / "ep.gif"
    assert main(["env", "render", "--data", str(data), "--episode", ep, "--out", str(out)]) == 0
    assert imageio.imread(out.with_suffix(".png")).ndim == 3
    frames = imageio.mimread(out)
    assert len(frames) >= 2  # start frame + one per step


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--agent", "oracle", "--episodes", "0"], "--episodes 0"),
        (["--agent", "oracle", "--episodes", "999"], "only 4 episodes"),
        (["--agent", "nobody", "--episodes", "1"], "invalid choice"),
        (["--split", "val", "--episodes", "1"], "val.json.gz"),
    ],
)
def test_bad_bench_input_exits_2_with_one_line(data, capsys, argv, match):
    assert run(bench(data, *argv)) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and "\n" not in err


def test_bad_render_and_generate_input_exits_2(data, tmp_path, capsys):
    argv = ["env", "render", "--data", str(data), "--episode", "missing", "--out", "x.gif"]
    assert main(argv) == 2
    assert "no episode with id 'missing'" in capsys.readouterr().err
    gen = ["env", "generate", "--out", str(tmp_path / "g"), "--families", "castle"]
    assert main([*gen, "--scenes", "test=1"]) == 2
    assert "unknown scene family 'castle'" in capsys.readouterr().err
    assert main([*gen[:-1], "apartment", "--scenes", "lots"]) == 2
    assert "--scenes" in capsys.readouterr().err
    assert main(["env", "bench", "--data", str(tmp_path / "none"), "--episodes", "1"]) == 2


def one_line_error(capsys, argv, *words):
    """The CLI refuses ``argv``: exit 2, nothing on stdout, one line on stderr with ``words``."""
    assert run(argv) == 2, argv
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1, (argv, err)
    for word in words:
        assert word in err, (argv, err)


def test_bad_out_is_one_line_and_nothing_is_lost(data, tmp_path, capsys):
    kept = tmp_path / "results.txt"
    kept.write_text("mine")
    gen = ["env", "generate", "--families", "cluttered", "--scenes", "test=1", "--episodes", "1"]
    one_line_error(capsys, [*gen, "--out", str(kept)], str(kept), "not a folder")
    assert kept.read_text() == "mine"
    one_line_error(capsys, [*gen, "--out", "/proc/edgenav-out"], "/proc/edgenav-out")
    render = ["env", "render", "--data", str(data), "--episode", "x", "--out"]
    one_line_error(capsys, [*render, str(tmp_path)], "is a folder")
    one_line_error(capsys, [*render, str(kept / "ep.gif")], str(kept / "ep.gif"))
    one_line_error(capsys, [*render, "/proc/edgenav-out/ep.gif"], "/proc/edgenav-out")


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--scenes", "-1"], ["--scenes", ">= 1"]),  # exited 0 with empty files
        (["--scenes", "0"], ["--scenes", ">= 1"]),
        (["--scenes", "test=0"], ["--scenes", ">= 1"]),
        (["--families", ","], ["--families", "empty item"]),
        (["--families", "cluttered,,office"], ["--families", "empty item"]),
        (["--seed", "-1"], ["--seed", "0..2**63-1"]),  # was a numpy traceback
    ],
)
def test_bad_generate_numbers_are_one_line_and_write_nothing(tmp_path, capsys, argv, words):
    out = tmp_path / "g"
    base = ["env", "generate", "--out", str(out), "--families", "cluttered", "--scenes", "test=1"]
    one_line_error(capsys, [*base, "--episodes", "1", *argv], *words)
    assert not out.exists() or not any(out.rglob("*"))


def test_negative_seed_in_bench_and_render(data, capsys):
    one_line_error(capsys, bench(data, "--seed", "-1"), "--seed")
    argv = ["env", "render", "--data", str(data), "--episode", "x", "--out", "x.gif"]
    one_line_error(capsys, [*argv, "--seed", "-1"], "--seed")


def subprocess_cli(argv, **kw):
    return subprocess.run([sys.executable, "-m", "edgenav.cli", *argv], stderr=subprocess.PIPE,
                          text=True, timeout=300, **kw)  # fmt: skip


def test_a_full_disk_while_generating_is_one_line_and_keeps_the_old_files(tmp_path):
    """RLIMIT_FSIZE stands in for a full disk: the first write past it fails (EFBIG)."""
    out = tmp_path / "data"
    out.mkdir()
    (out / "test.json.gz").write_bytes(b"an older dataset")
    limit = "import resource, signal; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); " \
            "resource.setrlimit(resource.RLIMIT_FSIZE, (2048, 2048)); "  # fmt: skip
    code = limit + "import sys; from edgenav.cli import main; sys.exit(main(sys.argv[1:]))"
    argv = ["env", "generate", "--out", str(out), "--families", "cluttered", "--scenes",
            "test=1", "--episodes", "2"]  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code, *argv], stderr=subprocess.PIPE,
                          text=True, timeout=300)  # fmt: skip
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "File too large" in done.stderr and str(out) in done.stderr
    assert (out / "test.json.gz").read_bytes() == b"an older dataset"
    assert not [p for p in out.rglob("*") if p.name.startswith(".")]  # no temp file left


def test_stdout_errors_are_one_line_and_a_closed_pipe_is_quiet(data):
    argv = bench(data, "--agent", "random", "--episodes", "1")
    with open("/dev/full", "w") as full:  # written through: a device is never replaced
        done = subprocess_cli(argv, stdout=full)
    assert done.returncode == 2 and done.stderr == (
        "edgenav: error: <stdout>: No space left on device\n"
    )
    child = subprocess.Popen([sys.executable, "-m", "edgenav.cli", *argv],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    child.stdout.close()  # the reader goes away before the first byte, like `| head -c 0`
    _, err = child.communicate(timeout=300)
    assert child.returncode == 141 and err == b""


def test_debug_logging_leaves_with_the_command(capsys):
    """--debug's handler wrote to the stderr of the command that set it, for the whole process:
    a later log record (another test, another caller) hit a closed stream."""
    import logging

    from edgenav.cli import main

    log = logging.getLogger("edgenav")
    before = list(log.handlers)
    with pytest.raises(SystemExit):
        main(["--debug", "--version"])
    assert log.handlers == before and capsys.readouterr().out.startswith("edgenav ")
