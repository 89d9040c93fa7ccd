"""Golden files: the refactors of the emulator and its CLI must change no number.

Each case runs a README example (fewer ``--steps`` where the README's default would be slow)
and compares what it prints, byte for byte, with ``tests/golden/<case>``: the ``--json`` of
``edgenav emulate``, a Perfetto trace, ``edgenav calibrate --json`` (the fitted constants) and
the oracle's ObjectNav metrics from ``edgenav env bench``. Paths in the inputs echo are relative
(each case runs in its own folder), and wall-clock figures are dropped from the bench output.
The emulator cases ask for ``--samples``: the golden files hold every step's latency, which
``--json`` prints only on request.

After a change that is meant to move numbers, rewrite them with
``GOLDEN_UPDATE=1 python -m pytest tests/test_golden.py`` and say why in the commit.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from edgenav.cli import main

GOLDEN = Path(__file__).resolve().parent / "golden"
UPDATE = os.environ.get("GOLDEN_UPDATE") == "1"
BENCH_TIMING = ("steps_per_s", "steps_per_s_cpu", "render_ms_mean", "data")
NAV_EXITS = ["--exit-layers", "6,12,18", "--exit-probs", "0.3,0.1,0.05"]
AGX = ["--profile", "jetson-agx-orin-64gb"]


def check(name: str, text: str) -> None:
    path = GOLDEN / name
    if UPDATE:
        path.parent.mkdir(exist_ok=True)
        path.write_text(text)
    assert path.is_file(), f"no golden file {path}: run with GOLDEN_UPDATE=1 once"
    assert text == path.read_text(), f"{name}: output differs from the golden file"


def cli(capsys, *argv: str) -> str:
    capsys.readouterr()
    assert main(list(argv)) == 0
    return capsys.readouterr().out


@pytest.fixture
def here(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def mlp_onnx(path: Path) -> None:
    """A small MLP block (LayerNorm, two GEMMs with bias, GELU, softmax) with fixed weights."""
    import numpy as np

    rng = np.random.default_rng(0)

    def init(name, *shape):
        return numpy_helper.from_array(rng.standard_normal(shape).astype(np.float32), name)

    nodes = [
        helper.make_node("LayerNormalization", ["x", "ln.w", "ln.b"], ["h"], axis=-1),
        helper.make_node("MatMul", ["h", "fc1.weight"], ["a"]),
        helper.make_node("Add", ["a", "fc1.bias"], ["ab"]),
        helper.make_node("Gelu", ["ab"], ["g"]),
        helper.make_node("MatMul", ["g", "fc2.weight"], ["o"]),
        helper.make_node("Add", ["o", "x"], ["r"]),
        helper.make_node("Softmax", ["r"], ["y"], axis=-1),
    ]
    graph = helper.make_graph(
        nodes,
        "mlp",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 64, 256])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 64, 256])],
        [
            init("ln.w", 256),
            init("ln.b", 256),
            init("fc1.weight", 256, 1024),
            init("fc1.bias", 1024),
            init("fc2.weight", 1024, 256),
        ],  # fmt: skip
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)])
    onnx.save(model, path)


def test_nav_step_nf4_agx(capsys, here):
    argv = ["emulate", "--arch", "openvla-7b", "--precision", "nf4", *AGX, "--workload",
            "nav-step", *NAV_EXITS, "--cpu-load", "0.7", "--steps", "50", "--json",
            "--samples"]  # fmt: skip
    check("emulate-nav-nf4-agx.json", cli(capsys, *argv))


def test_nav_step_fp16_nx_hot_with_trace(capsys, here):
    argv = ["emulate", "--arch", "openvla-7b", "--precision", "fp16", "--profile",
            "jetson-orin-nx-16gb", "--power-mode", "25W", "--workload", "nav-step",
            "--ambient-c", "45", "--cooling", "passive", "--period-ms", "200",
            "--trace-out", "step.json", "--steps", "50", "--json", "--samples",
            "--ignore-memory"]  # fmt: skip
    check("emulate-nav-fp16-nx.json", cli(capsys, *argv))
    check("emulate-nav-fp16-nx.trace.json", (here / "step.json").read_text())


def test_llm_decode_mlc(capsys, here):
    argv = ["emulate", "--arch", "llama-3.2-1b", "--precision", "w4a16", "--runtime", "mlc",
            *AGX, "--workload", "llm-decode", "--prompt-tokens", "16", "--new-tokens", "128",
            "--steps", "3", "--json", "--samples"]  # fmt: skip
    check("emulate-llm-decode-mlc.json", cli(capsys, *argv))


@pytest.mark.parametrize("runtime", ["tensorrt", "torch-eager", "mlc"])
def test_onnx_single_pass(capsys, here, runtime):
    mlp_onnx(here / "model.onnx")
    argv = ["emulate", "--onnx", "model.onnx", "--precision", "w8a8", "--profile",
            "jetson-orin-nano-8gb", "--workload", "single-pass", "--runtime", runtime,
            "--steps", "20", "--json", "--samples"]  # fmt: skip
    check(f"emulate-onnx-w8a8-{runtime}.json", cli(capsys, *argv))


def test_exported_nano_variant(capsys, here):
    cli(capsys, "export", "--variant", "edgenav-qe", "--scale", "nano", "--out", "nano-qe")
    for kernel in ("bnb", "fused"):
        argv = ["emulate", "--onnx", "nano-qe/manifest.json", *AGX, "--workload", "nav-step",
                *NAV_EXITS, "--nf4-kernel", kernel, "--steps", "50", "--json",
                "--samples"]  # fmt: skip
        check(f"emulate-nano-qe-{kernel}.json", cli(capsys, *argv))


def test_calibration_points(capsys):
    """`edgenav calibrate --json`: every calibration point's prediction, unchanged."""
    check("calibrate.json", cli(capsys, "calibrate", "--json"))


def test_env_oracle_metrics(capsys, here):
    cli(capsys, "env", "generate", "--out", "data", "--families", "cluttered,office",
        "--scenes", "test=1", "--episodes", "4", "--seed", "0")  # fmt: skip
    out = cli(capsys, "env", "bench", "--data", "data", "--agent", "oracle", "--episodes", "8",
              "--split", "test", "--seed", "0", "--json")  # fmt: skip
    metrics = {k: v for k, v in json.loads(out).items() if k not in BENCH_TIMING}
    check("env-bench-oracle.json", json.dumps(metrics, sort_keys=True, indent=1) + "\n")
