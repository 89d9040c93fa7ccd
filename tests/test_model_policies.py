"""Exit policies on synthetic head logits: dee, static (DeeR-VLA), none; losses and traces."""

import math

import numpy as np
import pytest
import torch

from edgenav.errors import EdgeNavError
from edgenav.model.exits import check_exit_layers, entropy, exit_weights, multi_exit_loss
from edgenav.model.policies import (
    agreement_distance,
    calibrate_static,
    make_policy,
    run_offline,
    static_thresholds,
    target_fractions,
    write_depth_trace,
)

LAYERS, DEPTH = (6, 12, 18), 32


def random_heads(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    scale = torch.rand(n, 4, 1, generator=g) * 6.0  # sharpness varies per sample and head
    return torch.randn(n, 4, 4, generator=g) * scale


def test_dee_exits_at_first_head_under_tau():
    heads = random_heads(500)
    tau = 0.75
    out = run_offline(make_policy("dee", tau=tau), heads, LAYERS, DEPTH)
    ent = entropy(heads)  # [N, 4]
    below = ent[:, :3] <= tau
    first = torch.where(below.any(1), below.float().argmax(1), torch.tensor(3))
    expected_layer = torch.tensor([*LAYERS, DEPTH])[first]
    assert torch.equal(out.exit_layer, expected_layer)
    assert torch.equal(out.action, heads[torch.arange(500), first].argmax(-1))
    assert 0 < (out.exit_layer < DEPTH).float().mean() < 1  # both outcomes occur
    # entropies are recorded exactly for the heads run, NaN after the exit
    ran = torch.arange(4)[None, :] <= first[:, None]
    assert torch.allclose(out.entropies[ran], ent[ran])
    assert torch.isnan(out.entropies[~ran]).all()


def test_dee_with_max_tau_always_exits_at_first_head():
    out = run_offline(make_policy("dee", tau=math.log(4)), random_heads(50), LAYERS, DEPTH)
    assert (out.exit_layer == 6).all()


@pytest.mark.parametrize("tau", [0.0, -0.1, math.log(4) + 1e-6, 2.0, float("nan")])
def test_dee_rejects_tau_outside_range(tau):
    with pytest.raises(EdgeNavError, match=r"tau=.*outside \(0, ln 4"):
        make_policy("dee", tau=tau)


def test_none_is_full_depth():
    out = run_offline(make_policy("none"), random_heads(64), LAYERS, DEPTH)
    assert (out.exit_layer == DEPTH).all()
    assert not torch.isnan(out.entropies).any()


def test_unknown_policy_lists_valid_names():
    with pytest.raises(EdgeNavError, match="valid: none, dee, static"):
        make_policy("patience")


def test_static_thresholds_reproduce_target_fractions():
    n = 1000
    heads = random_heads(n, seed=3)
    fractions = target_fractions(0.5, 3)  # p_k proportional to 0.5^k: most stop early
    policy = make_policy("static", thresholds=static_thresholds(heads, fractions))
    out = run_offline(policy, heads, LAYERS, DEPTH)
    counts = [int((out.exit_layer == layer).sum()) for layer in (6, 12, 18, 32)]
    expected = [0, math.floor(n * fractions[0]), math.floor(n * fractions[1])]
    assert counts[:3] == expected  # continuous distances: no ties, exact counts
    assert counts[3] == n - sum(expected)
    assert policy.thresholds[-1] == math.inf


def test_static_exits_when_consecutive_heads_agree():
    a = torch.tensor([[4.0, 0.0, 0.0, 0.0]])
    agree = torch.stack([a, a + 0.01, a, a], 1)[0:1]
    disagree = torch.stack([a, a.flip(-1), a.flip(-1), a], 1)
    heads = torch.cat([agree, disagree])
    out = run_offline(make_policy("static", thresholds=[0.1, 0.1, math.inf]), heads, LAYERS, DEPTH)
    assert out.exit_layer.tolist() == [12, 18]
    assert agreement_distance(heads[1, 1:2], heads[1, 0:1]) > 1.0


def test_calibrate_static_meets_budget():
    heads = random_heads(400, seed=5)
    for budget in (14.0, 20.0, 26.0):
        policy = calibrate_static(heads, LAYERS, DEPTH, budget_layers=budget)
        depth = run_offline(policy, heads, LAYERS, DEPTH).exit_layer.float().mean()
        assert depth <= budget
        assert depth > budget - 4.0  # the search uses most of the budget
    with pytest.raises(EdgeNavError, match="budget"):
        calibrate_static(heads, LAYERS, DEPTH, budget_layers=6.0)
    shallow = calibrate_static(heads, LAYERS, DEPTH, budget_layers=6.0, nearest=True)
    depth = run_offline(shallow, heads, LAYERS, DEPTH).exit_layer.float().mean()
    assert LAYERS[1] <= depth < 14.0  # never before the first decision point


def test_target_fractions_geometric():
    p = target_fractions(2.0, 3)
    assert np.isclose(p.sum(), 1.0) and np.allclose(p[1:] / p[:-1], 2.0)


def test_exit_layer_checks():
    assert check_exit_layers([6, 12, 18], 32) == (6, 12, 18)
    with pytest.raises(EdgeNavError, match=r"exit layer\(s\) \[40\] outside 1..31"):
        check_exit_layers([6, 40], 32)
    with pytest.raises(EdgeNavError, match="strictly increasing"):
        check_exit_layers([12, 6], 32)


def test_multi_exit_loss_weights_decrease_with_depth():
    alphas = exit_weights(LAYERS, DEPTH)
    assert alphas == sorted(alphas, reverse=True) and all(0 < a < 1 for a in alphas)
    g = torch.Generator().manual_seed(0)
    final, exits = torch.randn(8, 4, generator=g), [torch.randn(8, 4, generator=g) for _ in LAYERS]
    y = torch.randint(0, 4, (8,), generator=g)
    ce = torch.nn.functional.cross_entropy
    expected = ce(final, y) + sum(a * ce(e, y) for a, e in zip(alphas, exits, strict=True))
    assert torch.isclose(multi_exit_loss(final, exits, y, alphas), expected)


def test_write_depth_trace(tmp_path):
    path = write_depth_trace(tmp_path / "d" / "trace.txt", torch.tensor([6, 32, 12]))
    assert path.read_text() == "6\n32\n12\n"
    with pytest.raises(EdgeNavError, match=">= 1"):
        write_depth_trace(path, [0])
    assert path.read_text() == "6\n32\n12\n"  # a refused write leaves the old file intact
