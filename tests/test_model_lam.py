"""The navigation LAM: inputs, heads, and early exit that really skips the later layers."""

import math

import numpy as np
import pytest
import torch
from test_model_common import one_thread  # noqa: F401  (autouse fixture)

from edgenav.env.egomap import CHANNELS
from edgenav.errors import EdgeNavError
from edgenav.model.exits import entropy
from edgenav.model.lam import NAV_TOKENS, PROMPT_TOKENS, build_lam, prompt_ids, random_observations
from edgenav.model.policies import make_policy, run_offline


@pytest.fixture(scope="module")
def lam():
    return build_lam("nano")


@pytest.fixture(scope="module")
def batch(lam):
    return lam.prepare(random_observations(lam.config, 8, seed=1))


def count_layer_calls(lam, fn):
    calls = [0] * lam.num_layers
    hooks = [
        layer.register_forward_hook(lambda *_, i=i: calls.__setitem__(i, calls[i] + 1))
        for i, layer in enumerate(lam.backbone.layers)
    ]
    try:
        fn()
    finally:
        for h in hooks:
            h.remove()
    return calls


def test_exit_at_6_runs_layers_1_to_6_only(lam, batch):
    exit6 = make_policy("dee", tau=math.log(4))
    calls = count_layer_calls(lam, lambda: lam.act(batch, exit6))
    assert calls == [1] * 6 + [0] * 18
    calls = count_layer_calls(lam, lambda: lam.act(batch, make_policy("none")))
    assert calls == [1] * 24


def test_online_exits_match_offline_replay(lam, batch):
    """Shrinking the batch as samples exit gives exactly the decisions on full-depth logits."""
    with torch.no_grad():
        heads = lam(*batch)
    tau = float(entropy(heads[:, 0]).median())  # about half exit at layer 6
    policy = make_policy("dee", tau=tau)
    online, offline = lam.act(batch, policy), run_offline(policy, heads, lam.exit_layers, 24)
    assert len(set(online.exit_layer.tolist())) >= 2
    assert torch.equal(online.exit_layer, offline.exit_layer)
    assert torch.equal(online.action, offline.action)
    assert torch.allclose(online.logits, offline.logits, atol=1e-5)
    torch.testing.assert_close(
        online.entropies, offline.entropies, equal_nan=True, atol=1e-5, rtol=0
    )


def test_batch_equals_single_steps(lam):
    obs = random_observations(lam.config, 4, seed=2)
    together = lam.act(lam.prepare(obs), make_policy("none"))
    for i in range(4):
        one = lam.act({k: v[i] for k, v in obs.items()}, make_policy("none"))  # unbatched obs
        assert one.action.item() == together.action[i].item()
        assert torch.allclose(one.logits[0], together.logits[i], atol=1e-4)


def test_inputs_shape_and_tokens(lam, batch):
    pixels, ids, egomap = batch
    assert pixels.shape == (8, 4, 64, 64) and -1.0 <= pixels.min() and pixels.max() <= 1.0
    assert egomap.shape == (8, len(CHANNELS) * 2, 32, 32)
    assert -1.0 <= egomap.min() and egomap.max() <= 1.0
    assert ids.shape == (8, PROMPT_TOKENS) and lam.seq_len == 4 + 4 + PROMPT_TOKENS
    ids = prompt_ids(torch.tensor([[5]]), 1024)
    base = 1024 - NAV_TOKENS
    assert ids.tolist() == [[1, base + 5]]  # BOS, sofa
    no_history = {**random_observations(lam.config, 2, seed=3), "prev_actions": None}
    assert torch.equal(
        lam.prepare(no_history)[1], lam.prepare(random_observations(lam.config, 2, seed=3))[1]
    )
    goal_changes = lam.prepare(
        {**random_observations(lam.config, 1), "objectgoal": np.array([[2]])}
    )
    assert goal_changes[1][0, 1] == base + 2


def test_preprocessed_inputs_are_the_uint8_bytes_the_model_sees(lam):
    obs = random_observations(lam.config, 3, seed=4)
    inp = lam.preprocess(obs)
    assert inp.frame.dtype == torch.uint8 and inp.frame.shape == (3, 64, 64, 4)
    assert torch.equal(inp.egomap, torch.from_numpy(obs["egomap"]))
    for a, b in zip(inp.tensors(), lam.prepare(obs), strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"objectgoal": np.array([[7]])}, "objectgoal"),
        ({"rgb": np.zeros((1, 120, 160), np.uint8)}, "rgb"),
        ({"egomap": np.zeros((1, 16, 16, 14), np.uint8)}, "egomap"),
    ],
)
def test_bad_observations(lam, change, message):
    with pytest.raises(EdgeNavError, match=message):
        lam.prepare({**random_observations(lam.config, 1), **change})


def test_exit_layer_beyond_depth():
    with pytest.raises(EdgeNavError, match=r"exit layer\(s\) \[25\] outside 1..23"):
        build_lam("nano", exit_layers=(6, 12, 25))


def test_configurable_exits_and_seeded_init():
    a = build_lam("nano", exit_layers=(4, 8), seed=3)
    b = build_lam("nano", exit_layers=(4, 8), seed=3)
    assert len(a.exits) == 2 and a.exit_layers == (4, 8)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    x = a.prepare(random_observations(a.config, 2))
    assert a.act(x, make_policy("dee", tau=math.log(4))).exit_layer.tolist() == [4, 4]
