"""One meaning per variant name: `emulate --arch A --variant V` stores every part as V's export
does (the variant table's one precision map), and the output says which part is in what."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from edgenav.cli import main
from edgenav.model.export import _with_lam_details
from edgenav.model.variant_table import EXIT_LAYERS, VARIANTS
from orin_emu.manifest import Manifest

RUN = ["--profile", "jetson-agx-orin-32gb", "--workload", "nav-step", "--steps", "2"]


@pytest.fixture(scope="module")
def arch(tmp_path_factory, tiny_vla):
    """A tiny VLA deep enough for the variants' exits (6/12/18)."""
    cfg = {**tiny_vla, "name": "tiny-vla-deep"}
    cfg["text_config"] = {**cfg["text_config"], "num_hidden_layers": max(EXIT_LAYERS) + 2}
    path = tmp_path_factory.mktemp("deep") / "config.json"
    path.write_text(json.dumps(cfg))
    return str(path)


def _emulate(capsys, *argv) -> dict:
    assert main(["emulate", *argv, *RUN, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def _as_exported(capsys, arch, variant, folder) -> str:
    """The architecture's graphs with manifest.json written by `edgenav export`'s own hook."""
    from edgenav.model.arch_export import export_arch

    graphs = export_arch(arch, VARIANTS[variant].exit_layers).parent
    shutil.copytree(graphs, folder)
    manifest, _ = Manifest.read(folder)
    _with_lam_details(manifest, torch.nn.Module(), VARIANTS[variant], False).write(folder)
    return str(folder)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_arch_route_and_export_route_agree(capsys, arch, variant, tmp_path):
    by_arch = _emulate(capsys, "--arch", arch, "--variant", variant)
    by_export = _emulate(capsys, "--onnx", _as_exported(capsys, arch, variant, tmp_path / "x"))
    assert by_arch["peak_memory_gb"] == pytest.approx(by_export["peak_memory_gb"], abs=5e-3)
    assert by_arch["inputs"]["parts"] == by_export["inputs"]["parts"]
    fmt = VARIANTS[variant].precision
    assert by_arch["inputs"]["parts"]["decoder linears"] == fmt
    assert by_arch["inputs"]["parts"]["vision towers + projectors"] == "fp16"


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_default_depth_is_the_variants_measured_exit_mix(capsys, arch, variant, tmp_path):
    """Without --exit-probs a variant with exits leaves where the shipped agent left on val
    (its export carries the mix), and the output names the source; the others run full depth."""
    by_arch = _emulate(capsys, "--arch", arch, "--variant", variant)
    by_export = _emulate(capsys, "--onnx", _as_exported(capsys, arch, variant, tmp_path / "x"))
    source = by_arch["depth_source"]
    assert source == by_export["depth_source"]
    assert by_arch["mean_exit_layer"] == by_export["mean_exit_layer"]
    if VARIANTS[variant].exit_layers:
        assert source.startswith("measured (shipped LAM: ") and "val episodes" in source
    else:
        assert source == "full depth (no exit mix given)"


def test_shipped_lam_measured_every_exit_variant():
    from edgenav.model.exit_mix import measured_exit_mix

    for name, v in VARIANTS.items():
        mix = measured_exit_mix(name, EXIT_LAYERS)
        assert (mix is not None) == bool(v.exit_layers), name
        if mix is not None:
            assert len(mix.probs) == len(EXIT_LAYERS) and 0 < sum(mix.probs) <= 1


def test_uniform_precision_is_shown_per_part(capsys, arch):
    """A bare --precision quantizes the vision towers too; the output now says so."""
    assert main(["emulate", "--arch", arch, "--precision", "nf4", *RUN]) == 0
    parts = next(line for line in capsys.readouterr().out.splitlines() if line[:5] == "parts")
    assert "vision towers + projectors nf4" in parts and "decoder linears nf4" in parts
    qe = _emulate(capsys, "--arch", arch, "--variant", "edgenav-qe")
    uniform = _emulate(capsys, "--arch", arch, "--precision", "nf4")
    assert qe["peak_memory_gb"] > uniform["peak_memory_gb"]  # FP16 vision weighs more


@pytest.mark.parametrize(
    "extra", [["--precision", "nf4"], ["--exit-layers", "6"], ["--variant", "nope"]]
)
def test_variant_conflicts_are_one_line_exit_2(capsys, arch, extra):
    try:  # argparse's own errors (an unknown choice) exit through SystemExit
        code = main(["emulate", "--arch", arch, "--variant", "edgenav-qe", *extra, *RUN])
    except SystemExit as stop:
        code = stop.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error" in err


def test_variant_exits_run_with_exit_probs(capsys, arch):
    out = _emulate(capsys, "--arch", arch, "--variant", "edgenav-qe", "--exit-probs", "1,0,0")
    assert out["mean_exit_layer"] == EXIT_LAYERS[0]


def test_a_full_depth_variant_refuses_exit_probs(capsys, arch):
    argv = ["emulate", "--arch", arch, "--variant", "fp16", "--exit-probs", "1,0,0", *RUN]
    assert main(argv) == 2
    assert "no exit policy" in capsys.readouterr().err
