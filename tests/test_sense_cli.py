"""`edgenav env generate|bench|render` end to end, and bad input -> one line, exit 2."""

import json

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
