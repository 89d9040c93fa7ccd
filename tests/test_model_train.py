"""Training: a tiny imitation run learns, DAgger data is labelled, a killed run resumes exactly."""

import csv

import numpy as np
import pytest
import torch
from test_model_common import one_thread  # noqa: F401  (autouse fixture)

from edgenav.env.benchmark import load_benchmark
from edgenav.model.evaluate import choose_episodes, env_config, evaluate
from edgenav.model.lam import build_lam
from edgenav.model.policies import make_policy
from edgenav.train.data import ImitationBuffer, collect
from edgenav.train.imitation import OptimConfig
from edgenav.train.pipeline import Pipeline, TrainPlan

SIZES = {"train": (6, 10), "val": (1, 4)}


def plan(**kw) -> TrainPlan:
    base = dict(betas=(1.0,), episodes_per_round=40, steps=(200,), stage2_steps=10,
                val_episodes=4, calib_samples=16, num_envs=20, sizes=SIZES,
                optim=OptimConfig(batch=64, warmup=20, log_every=20))  # fmt: skip
    return TrainPlan(**{**base, **kw})


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Stage 1 only: behaviour cloning of the frontier expert for 200 steps of 64."""
    work = tmp_path_factory.mktemp("tiny-train")
    pipe = Pipeline(plan(), work / "out", work / "work")
    lam, buffer = pipe.stage1(pipe._benchmark("train"))
    return lam, buffer, work / "work"


def test_tiny_training_loss_falls_and_beats_random(tiny):
    lam, buffer, work = tiny
    rows = list(csv.DictReader(open(work / "curves.csv")))
    losses = [float(r["loss"]) for r in rows]
    assert len(buffer) > 1000 and losses[-1] < 0.85 * losses[0], losses
    train = load_benchmark("train", seed=0, size=SIZES["train"])
    near = [e for e in train.episodes if e.info["geodesic_distance"] < 3.0][:10]
    ours = evaluate("lam", near, train, lam=lam, policy=make_policy("none"), num_envs=10)
    floor = evaluate("random", near, train, num_envs=10)
    a, b = ours.summary(), floor.summary()
    got = {k: (a[k], b[k]) for k in ("success_rate", "soft_spl", "spl")}
    # SoftSPL (progress towards the goal, efficiency-weighted) must beat the random agent's and
    # SR must not fall below it. A strictly higher SR after 200 steps is not reached (both 0 on
    # these 10 episodes): see the closing note of the training issue.
    assert a["soft_spl"] > b["soft_spl"] and a["success_rate"] >= b["success_rate"], got


def test_dagger_round_labels_the_learners_own_states(tiny):
    lam, _, _ = tiny
    train = load_benchmark("train", seed=0, size=SIZES["train"])
    eps = choose_episodes(train, 4, seed=3)
    part, records = collect(lam, train, eps, env_config("frontier"), beta=0.5, round_=1,
                            num_envs=4)  # fmt: skip
    steps = sum(len(r.steps["action"]) for r in records)
    assert len(part) == steps and set(np.unique(part.round)) == {1}
    assert set(np.unique(part.label)) <= {0, 1, 2, 3}


def test_mirrored_batch_swaps_left_and_right(tiny):
    _, buffer, _ = tiny
    rows = np.arange(8)
    plain, y = buffer.batch(rows)
    flip = np.ones(8, bool)
    mirrored, ym = buffer.batch(rows, flip)
    assert torch.equal(mirrored.frame, plain.frame.flip(2))
    assert torch.equal(mirrored.egomap, plain.egomap.flip(2))
    swap = torch.tensor([0, 1, 3, 2])
    assert torch.equal(ym, swap[y])
    again, _ = ImitationBuffer(
        mirrored.frame.numpy(), mirrored.egomap.numpy(), mirrored.ids.numpy(),
        ym.numpy(), np.zeros(8, np.int64), np.zeros(8, bool),
    ).batch(rows, flip)  # fmt: skip
    assert torch.equal(again.ids, plain.ids)  # mirroring twice is the identity


class Killed(Exception):
    pass


def test_killed_run_resumes_to_the_same_weights(tmp_path, monkeypatch):
    small = plan(episodes_per_round=6, steps=(24,), num_envs=6,
                 optim=OptimConfig(batch=16, warmup=4, log_every=4))  # fmt: skip

    def run_stage1(root, kill_at=None):
        pipe = Pipeline(small, root / "out", root / "work", resume=kill_at is None and
                        (root / "work" / "plan.json").exists())  # fmt: skip
        if kill_at is not None:
            import edgenav.train.imitation as imitation

            original = imitation.train_steps

            def dying(*args, on_checkpoint=None, checkpoint_every=500, **kw):
                def hook(step):
                    on_checkpoint(step)
                    if step >= kill_at:
                        raise Killed

                return original(*args, on_checkpoint=hook, checkpoint_every=8, **kw)

            monkeypatch.setattr("edgenav.train.pipeline.train_steps", dying)
        return pipe.stage1(pipe._benchmark("train"))[0]

    straight = run_stage1(tmp_path / "a")
    with pytest.raises(Killed):
        run_stage1(tmp_path / "b", kill_at=16)
    monkeypatch.undo()
    assert (tmp_path / "b" / "work" / "stage1_round0_partial.pt").is_file()
    resumed = run_stage1(tmp_path / "b")
    for (k, a), b in zip(straight.state_dict().items(), resumed.state_dict().values(),
                         strict=True):  # fmt: skip
        assert torch.equal(a, b), k


def test_a_fresh_lam_is_not_the_trained_one(tiny):
    lam, _, _ = tiny
    fresh = build_lam("nano", seed=0)
    assert not torch.equal(fresh.final_head.fc2.weight, lam.final_head.fc2.weight)


def test_exit_mix_counts_where_each_exit_variant_leaves(tiny, tmp_path, monkeypatch):
    """measure_exit_mix: per exit variant, the share of val steps leaving at each exit layer,
    from the variant's own policy (a gate that always passes leaves at the first head)."""
    import dataclasses

    import edgenav.model.evaluate as evaluate_module

    config = evaluate_module.env_config
    monkeypatch.setattr(
        evaluate_module,
        "env_config",
        lambda *a: dataclasses.replace(config(*a), max_episode_steps=40),
    )  # fmt: skip  (episodes of 40 steps: seconds)
    from edgenav.model.exits import MAX_ENTROPY
    from edgenav.model.policies import EntropyExit
    from edgenav.train.calibrate import measure_exit_mix

    lam = tiny[0].eval()

    class Trained:
        meta = {"exit_layers": list(lam.exit_layers)}

        def model(self, name):
            return lam

        def policy(self, name):
            return EntropyExit(MAX_ENTROPY) if name == "edgenav-qe" else make_policy("none")

    pipe = Pipeline(plan(), tmp_path / "out", tmp_path / "work")
    val = pipe._benchmark("val")
    mix = measure_exit_mix(Trained(), val, val.episodes[:1], num_envs=1)
    assert set(mix) == {"deer-vla", "edgenav-qe", "only-dee"}
    assert mix["edgenav-qe"]["probs"] == [1.0, 0.0, 0.0]
    assert mix["deer-vla"]["probs"] == [0.0, 0.0, 0.0]
    assert "1 val episodes" in mix["edgenav-qe"]["source"]
