"""Workload plans: chunk structure, depth traces and option validation (one-line errors)."""

from __future__ import annotations

import numpy as np
import pytest

from orin_emu.errors import EmuError
from orin_emu.workload import WorkloadOptions, build_plan, read_depth_trace


@pytest.fixture
def model(fake_model):
    return fake_model(layers=8, exits=(2, 4, 6))


def test_nav_step_chunks_end_at_exits_and_heads(model):
    plan = build_plan(
        "nav-step",
        model,
        WorkloadOptions(steps=10, exit_layers=(2, 4, 6), exit_probs=(0.1, 0.1, 0.1)),
    )
    assert len(plan.chunks) == 4 and plan.route_layers == (2, 4, 6, 8)
    first = [p.segment for p in plan.chunks[0].passes]
    assert first == ["vision", "embed", "decoder", "decoder", "exit_2"]
    assert [p.layer for p in plan.chunks[3].passes if p.layer] == [7, 8]
    assert plan.chunks[3].passes[-1].segment == "final"
    assert plan.routes[1] == (0, 1)


def test_depth_trace_drives_the_routes(model, tmp_path):
    trace = tmp_path / "depth.txt"
    trace.write_text("2\n8\n# a comment\n\n4\n6\n")
    plan = build_plan("nav-step", model, WorkloadOptions(steps=6, depth_trace=str(trace)))
    assert list(np.asarray(plan.route_layers)[plan.step_routes]) == [2, 8, 4, 6, 2, 8]


@pytest.mark.parametrize(
    "text, where",
    [("2\nx\n", ":2:"), ("2\n9\n", ":2:"), ("0\n", ":1:"), ("", "no steps"), ("2.5\n", ":1:")],
)
def test_malformed_depth_trace_is_one_line(tmp_path, text, where):
    trace = tmp_path / "depth.txt"
    trace.write_text(text)
    with pytest.raises(EmuError, match=where) as err:
        read_depth_trace(trace, 8)
    assert "\n" not in str(err.value)


def test_depth_trace_layer_that_is_no_exit(model, tmp_path):
    trace = tmp_path / "depth.txt"
    trace.write_text("3\n")
    with pytest.raises(EmuError, match=r"exit layer\(s\) \[3\]"):
        build_plan(
            "nav-step",
            model,
            WorkloadOptions(steps=2, depth_trace=str(trace), exit_layers=(2, 4, 6)),
        )


@pytest.mark.parametrize(
    "opts, match",
    [
        (dict(exit_layers=(2, 9), exit_probs=(0.1, 0.1)), "not inside the model's depth"),
        (dict(exit_layers=(4, 2), exit_probs=(0.1, 0.1)), "strictly increasing"),
        (dict(exit_layers=(2, 4), exit_probs=(0.7, 0.5)), "summing to <= 1"),
        (dict(exit_layers=(2, 4), exit_probs=(0.1,)), "1 values for 2"),
        (dict(exit_layers=(2,), exit_probs=(-0.1,)), "each in"),
        (dict(steps=0), "--steps"),
        (dict(new_tokens=-3), "--new-tokens"),
        (dict(exit_layers=(3,), exit_probs=(0.2,)), "no exit head after layer 3"),
    ],
)
def test_bad_options(model, opts, match):
    with pytest.raises(EmuError, match=match):
        build_plan("nav-step", model, WorkloadOptions(**opts))


def test_unknown_workload_and_exits_on_decode(model):
    with pytest.raises(EmuError, match="unknown workload 'chat'"):
        build_plan("chat", model, WorkloadOptions())
    with pytest.raises(EmuError, match="apply to nav-step"):
        build_plan("llm-decode", model, WorkloadOptions(exit_layers=(2,), exit_probs=(0.5,)))


def test_decode_plan_grows_the_cache(model):
    plan = build_plan("llm-decode", model, WorkloadOptions(steps=1, prompt_tokens=10, new_tokens=5))
    assert [c.decode_tokens for c in plan.chunks] == [0, 1, 1, 1, 1]
    assert [c.passes[1].past for c in plan.chunks[1:]] == [10, 11, 12, 13]
    assert plan.chunks[0].prefill_tokens == 10


def _with_mix(model, probs, source="val, 40 episodes"):
    import dataclasses

    from orin_emu.manifest import ExitMix

    model.manifest = dataclasses.replace(model.manifest, exit_mix=ExitMix(probs, source))
    return model


def test_measured_exit_mix_is_the_default_depth_and_is_named(model):
    """An export carrying its agent's exit mix is priced where the agent leaves (it ran at full
    depth unless the caller guessed --exit-probs), and the plan says where the depths came from."""
    plan = build_plan("nav-step", _with_mix(model, (0.6, 0.0, 0.1)), WorkloadOptions(steps=2000))
    layers = np.asarray(plan.route_layers)[plan.step_routes]
    assert plan.exit_layers == (2, 4, 6)
    assert abs((layers == 2).mean() - 0.6) < 0.04 and (layers == 4).sum() == 0
    assert abs((layers == 8).mean() - 0.3) < 0.04
    assert plan.meta["depth_source"] == "measured (val, 40 episodes)"


def test_given_exit_probs_override_the_measured_mix(model):
    opts = WorkloadOptions(steps=50, exit_layers=(2, 4, 6), exit_probs=(0.0, 0.0, 0.0))
    plan = build_plan("nav-step", _with_mix(model, (0.9, 0.0, 0.0)), opts)
    assert set(np.asarray(plan.route_layers)[plan.step_routes]) == {8}
    assert plan.meta["depth_source"] == "--exit-probs"
    bare = build_plan("nav-step", model.__class__(), WorkloadOptions(steps=5))
    assert bare.meta["depth_source"] == "full depth (no exit mix given)"


@pytest.mark.parametrize(
    "mix", [{"probs": [0.5, 0.6, 0.0]}, {"probs": [0.5]}, {"probs": "0.5"}, [0.1, 0.1, 0.1]]
)
def test_bad_exit_mix_in_a_manifest_is_one_line(mix):
    from orin_emu.manifest import ExitMix

    with pytest.raises(EmuError, match=r"exit_mix: needs probs, one in \[0, 1\] per exit layer"):
        ExitMix.parse(mix, (2, 4, 6), "manifest.json: exit_mix")


def test_sliding_window_decoder_reads_at_most_its_window(model):
    """A decoder with kv_window W is priced on W - 1 cached keys however long the context."""
    from dataclasses import replace

    segs = tuple(replace(s, kv_window=4) if s.role == "decoder" else s
                 for s in model.manifest.segments)  # fmt: skip
    model.manifest = replace(model.manifest, segments=segs)
    opts = WorkloadOptions(steps=1, prompt_tokens=10, new_tokens=3)
    passes = [p for c in build_plan("llm-decode", model, opts).chunks for p in c.passes]
    assert {p.past for p in passes if p.layer} == {0, 3}  # prefill, then capped at W - 1
    assert max(p.past for p in passes if not p.layer) == 11  # embed/head: the real position
