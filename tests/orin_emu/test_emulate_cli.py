"""`edgenav emulate` end to end on a tiny exported VLA / Llama / ONNX graph: contract and errors."""

from __future__ import annotations

import json
import stat

import onnx
import pytest
from onnx import TensorProto, helper

from edgenav.cli import main

CONTRACT = {
    "latency_ms",
    "peak_memory_gb",
    "achieved_tflops",
    "energy_mj_per_step",
    "decode_tokens_per_s",
    "prefill_tokens_per_s",
    "exit_ratio",
    "inputs",
}
PROFILE = ["--profile", "jetson-agx-orin-64gb"]


@pytest.fixture(scope="module")
def env(tmp_path_factory, tiny_vla):
    """Private caches and the tiny configs, shared by the module (one export each)."""
    root = tmp_path_factory.mktemp("cli")
    mp = pytest.MonkeyPatch()
    mp.setenv("EDGENAV_CACHE", str(root / "edgenav"))
    mp.setenv("ORIN_EMU_CACHE", str(root / "orin_emu"))
    vla = root / "tiny-vla" / "config.json"
    vla.parent.mkdir()
    vla.write_text(json.dumps(tiny_vla))
    llm = root / "tiny-llm" / "config.json"
    llm.parent.mkdir()
    llm.write_text(json.dumps({"name": "tiny-llm", **tiny_vla["text_config"]}))
    yield {"root": root, "vla": str(vla), "llm": str(llm)}
    mp.undo()


def run(capsys, *argv):
    try:
        code = main([str(a) for a in argv])
    except SystemExit as stop:  # argparse's own errors (invalid choice, bad list)
        code = stop.code
    out, err = capsys.readouterr()
    return code, out, err


def nav(env, *extra):
    return [
        "emulate",
        "--arch",
        env["vla"],
        "--precision",
        "nf4",
        *PROFILE,
        "--workload",
        "nav-step",
        "--exit-layers",
        "1,2",
        "--exit-probs",
        "0.4,0.2",
        "--steps",
        "40",
        "--cpu-load",
        "0.5",
        *extra,
    ]


def test_nav_step_json_contract_and_determinism(env, capsys):
    code, out, _ = run(capsys, *nav(env, "--json", "--seed", "3"))
    assert code == 0
    result = json.loads(out)
    assert set(result) >= CONTRACT
    assert set(result["latency_ms"]) == {"mean", "p50", "p95", "p99", "min", "max"}
    assert result["decode_tokens_per_s"] is None and result["prefill_tokens_per_s"] is None
    assert set(result["exit_ratio"]["per_exit"]) == {"1", "2"}
    echo = result["inputs"]
    assert echo["precision"] == "nf4" and echo["exit_layers"] == [1, 2] and echo["seed"] == 3
    assert echo["cpu_load"] == 0.5 and echo["power_mode"] == "MAXN" and echo["thermal"] is True
    assert result["peak_memory_gb"] > 0.6 and result["achieved_tflops"] > 0
    _, again, _ = run(capsys, *nav(env, "--json", "--seed", "3"))
    assert again == out
    _, other, _ = run(capsys, *nav(env, "--json", "--seed", "4"))
    assert json.loads(other)["latency_ms"] != result["latency_ms"]


def test_table_and_trace(env, capsys, tmp_path):
    trace = tmp_path / "t" / "trace.json"
    code, out, _ = run(capsys, *nav(env, "--trace-out", trace, "--runtime", "torch-eager"))
    assert code == 0 and "latency ms" in out and "early exits" in out
    events = json.loads(trace.read_text())["traceEvents"]
    assert any(e.get("tid") == 2 and e["ph"] == "X" for e in events)


def test_llm_decode_rates(env, capsys):
    code, out, _ = run(
        capsys,
        "emulate",
        "--arch",
        env["llm"],
        "--precision",
        "w4a16",
        *PROFILE,
        "--runtime",
        "mlc",
        "--workload",
        "llm-decode",
        "--prompt-tokens",
        "8",
        "--new-tokens",
        "6",
        "--steps",
        "2",
        "--json",
    )
    assert code == 0
    result = json.loads(out)
    assert result["decode_tokens_per_s"] > 0 and result["prefill_tokens_per_s"] > 0


def test_single_pass_onnx(env, capsys, tmp_path):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT16, [64, 256])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT16, [64, 512])
    w = helper.make_tensor("w", TensorProto.FLOAT16, [256, 512], [0.0] * (256 * 512))
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["m"]), helper.make_node("Relu", ["m"], ["y"])],
        "g",
        [x],
        [y],
        [w],
    )
    path = tmp_path / "mm.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    code, out, _ = run(
        capsys,
        "emulate",
        "--onnx",
        path,
        *PROFILE,
        "--workload",
        "single-pass",
        "--steps",
        "5",
        "--json",
        "--no-thermal",
    )
    assert code == 0 and json.loads(out)["latency_ms"]["mean"] > 0


@pytest.mark.parametrize(
    "extra, where",
    [
        (["--cpu-load", "-0.5"], "--cpu-load"),
        (["--seed", "-1"], "--seed"),
        (["--period-ms", "0"], "--period-ms"),
        (["--clock-cap", "2"], "--clock-cap"),
        (["--steps", "0"], "--steps"),
        (["--power-mode", "TURBO"], "TURBO"),
        (["--cooling", "liquid-helium"], "liquid-helium"),
        (["--ambient-c", "400"], "--ambient-c"),
        (["--exit-probs", "0.4,,0.2"], "empty item"),  # the empty item was silently dropped
        (["--exit-layers", "1,2,"], "empty item"),
        (["--thermal-start", "warm"], "--thermal-start"),
        (["--thermal-start", "10"], "--thermal-start 10.0"),  # below the 25 C ambient
        (["--thermal-start", "steady", "--no-thermal"], "needs the thermal model"),
    ],
)
def test_bad_numbers_and_names_exit_2_with_one_line(env, capsys, extra, where):
    code, out, err = run(capsys, *nav(env, *extra))
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and where in err


def test_bad_model_inputs(env, capsys, tmp_path):
    base = ["emulate", *PROFILE, "--workload", "nav-step"]
    cases = [
        (["--arch", "no-such-arch"], "no-such-arch"),
        (["--arch", env["vla"], "--exit-layers", "1,9", "--exit-probs", "0.1,0.1"], "depth"),
        (["--arch", env["vla"], "--exit-layers", "1,2", "--exit-probs", "0.8,0.5"], "<= 1"),
        (["--arch", env["vla"], "--profile", "jetson-xavier"], "jetson-xavier"),
        (["--arch", env["vla"], "--runtime", "tvm"], "tvm"),
    ]
    bad_trace = tmp_path / "depth.txt"
    bad_trace.write_text("1\nfour\n")
    cases.append((["--arch", env["vla"], "--depth-trace", bad_trace], "depth.txt:2"))
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"\x08\x07garbage")
    cases.append((["--onnx", broken, "--workload", "single-pass"], "broken.onnx"))
    for extra, where in cases:
        code, out, err = run(capsys, *base, *extra)
        assert code == 2, (extra, err)
        assert len(err.strip().splitlines()) == 1 and where in err, (extra, err)


def test_trace_out_to_a_full_disk_is_one_line_and_the_device_stays(env, capsys, char_device):
    full = char_device("full", 7)
    code, out, err = run(capsys, *nav(env, "--trace-out", full))
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "No space left on device" in err and str(full) in err
    assert stat.S_ISCHR(full.stat().st_mode)


def test_json_has_per_step_samples_only_on_request(env, capsys):
    code, out, _ = run(capsys, *nav(env, "--json"))
    assert code == 0 and "latency_samples_ms" not in json.loads(out)
    code, out, _ = run(capsys, *nav(env, "--json", "--samples"))
    samples = json.loads(out)["latency_samples_ms"]
    assert code == 0 and len(samples) == 40 and min(samples) > 0
    code, out, err = run(capsys, *nav(env, "--samples"))
    assert code == 2 and "--samples" in err and len(err.strip().splitlines()) == 1


def test_a_config_that_does_not_fit_is_an_outcome_not_figures(env, capsys, tmp_path):
    """A 1M-token vocabulary at width 4096 (8.2 GB of FP16 embeddings) on an 8 GB Nano: a real
    module fails to load it, so there is one line and exit status 3, ``fits: false`` and no
    latency in --json; --ignore-memory emulates it anyway (old code: exit 0 with latencies)."""
    cfg = json.loads(open(env["llm"]).read()) | {"vocab_size": 1_000_000, "hidden_size": 4096}
    big = tmp_path / "big.json"
    big.write_text(json.dumps(cfg | {"name": "tiny-llm-wide-vocab"}))
    argv = ["emulate", "--arch", big, "--precision", "fp16", "--profile", "jetson-orin-nano-8gb",
            "--workload", "llm-decode", "--steps", "2", "--new-tokens", "2"]  # fmt: skip
    code, out, err = run(capsys, *argv)
    assert (code, err) == (3, "")
    (line,) = out.splitlines()
    assert line.startswith("does not fit: needs ") and line.endswith(", module has 6.80 GB usable")
    code, out, _ = run(capsys, *argv, "--json")
    s = json.loads(out)
    assert code == 3 and s["fits"] is False and s["peak_memory_gb"] > 8.2
    assert s["does_not_fit"] == line and not {"latency_ms", "decode_tokens_per_s"} & set(s)
    code, out, _ = run(capsys, *argv, "--json", "--ignore-memory")
    s = json.loads(out)
    assert code == 0 and s["fits"] is False and s["latency_ms"]["p95"] > 0
    assert any(w.startswith(line) for w in s["warnings"])
    code, out, _ = run(capsys, *nav(env, "--json"))
    assert code == 0 and json.loads(out)["fits"] is True


def test_thermal_start_is_echoed_and_starts_there(env, capsys):
    code, out, _ = run(capsys, *nav(env, "--json", "--thermal-start", "70"))
    s = json.loads(out)
    assert code == 0 and s["inputs"]["thermal_start"] == 70.0 and s["timeline"]["temp_c"][0] == 70
