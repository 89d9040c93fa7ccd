"""`edgenav eval` on the shipped LAM: the JSON contract, paired episodes, outputs, errors."""

import json
import math

import pytest
from test_model_common import one_thread  # noqa: F401  (autouse fixture)

from edgenav.cli import main
from edgenav.model.trained import TrainedLAM
from orin_emu.workload import read_depth_trace

SMALL = ["--episodes", "3", "--split", "val", "--seed", "0", "--num-envs", "3"]


def run_json(capsys, *args) -> dict:
    assert main(["eval", *SMALL, *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_json_contract_with_intervals_and_the_exit_breakdown(capsys, tmp_path):
    out = run_json(capsys, "--variant", "edgenav-qe", "--out", str(tmp_path))
    for key in ("success_rate", "spl", "soft_spl", "exit_ratio", "mean_exit_layer"):
        lo, hi = out["ci95"][key]
        assert lo <= out[key] <= hi or math.isclose(lo, hi)
    assert out["variant"] == "edgenav-qe" and out["episodes"] == 3
    assert out["tau"] == TrainedLAM.open().tau
    assert {r["context"] for r in out["exit_breakdown"]} >= {"turn", "near goal"}
    steps = (tmp_path / "steps.csv").read_text().splitlines()
    assert len(steps) == out["steps"] + 1 and "entropy_3" in steps[0]
    trace = read_depth_trace(tmp_path / "depth_trace.txt", 24)
    assert len(trace) == out["steps"] and set(trace.tolist()) <= {6, 12, 18, 24}
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == out["steps"]


def test_same_arguments_same_numbers_and_same_episodes_for_every_variant(capsys, tmp_path):
    a = run_json(capsys, "--variant", "fp16", "--out", str(tmp_path / "a"))
    b = run_json(capsys, "--variant", "fp16")
    assert a.pop("steps_per_s") > 0 and b.pop("steps_per_s") > 0  # a timing, not a result
    assert a == b
    run_json(capsys, "--variant", "gptq-4bit", "--out", str(tmp_path / "g"))
    ids = [(tmp_path / d / "episodes.csv").read_text().splitlines()[1:] for d in ("a", "g")]
    assert [r.split(",")[0] for r in ids[0]] == [r.split(",")[0] for r in ids[1]]


def test_floor_and_ceiling_through_the_same_code(capsys):
    oracle = run_json(capsys, "--agent", "oracle")
    random = run_json(capsys, "--agent", "random")
    assert oracle["success_rate"] >= random["success_rate"]
    assert "exit_ratio" not in oracle and oracle["variant"] == "oracle"


def test_a_registered_agent_kind_is_a_cli_choice(capsys):
    from edgenav.model.evaluate import AGENT_KINDS, AgentKind, RandomBatchAgent

    kind = AgentKind("other-random", "a second floor", lambda *a: RandomBatchAgent(a[3] + 1))
    AGENT_KINDS.register(kind)
    try:
        out = run_json(capsys, "--agent", "other-random")
    finally:
        AGENT_KINDS.unregister(kind.name)
    assert out["variant"] == "other-random" and "exit_ratio" not in out


@pytest.mark.parametrize(
    "args, message",
    [
        (["--variant", "fp32"], "invalid choice"),
        (["--tau", "2.0"], "outside"),
        (["--tau", "0"], "outside"),
        (["--episodes", "0"], "--episodes"),
        (["--episodes", "100000"], "--episodes"),
        (["--family", "castle"], "unknown scene family"),
        (["--num-envs", "0"], "--num-envs"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(capsys, args, message):
    try:
        code = main(["eval", *SMALL, *args])
    except SystemExit as stop:  # argparse's own errors exit from the parser
        code = stop.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_checkpoints_of_another_variant_or_shape_are_refused(capsys, tmp_path):
    trained = TrainedLAM.open()
    bad = tmp_path / "bad"
    bad.mkdir()
    for name in ("lam.json", "calib.npz"):
        (bad / name).write_bytes((trained.root / name).read_bytes())
    stage2 = (trained.root / "stage2.safetensors").read_bytes()
    (bad / "stage1.safetensors").write_bytes(stage2)  # adapters where full weights belong
    (bad / "stage2.safetensors").write_bytes(stage2)
    assert main(["eval", *SMALL, "--variant", "fp16", "--checkpoint", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "stage1.safetensors" in err and len(err.splitlines()) == 1
    assert main(["eval", *SMALL, "--checkpoint", str(tmp_path / "nothing")]) == 2
    assert "not a trained LAM folder" in capsys.readouterr().err
