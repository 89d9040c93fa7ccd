"""Adapters of another rank for the LoRA-rank sweep: trained once, cached as trained folders.

Each rank r gets stage 2 again, at a budget this CPU affords: NF4(stage 1) frozen, fresh LoRA
(r, alpha 16, on q and v) and the exit + final heads trained with the multi-exit loss for
``STEPS`` steps of ``BATCH`` on the frontier expert's own rollouts of ``EPISODES`` train-split
episodes (beta = 1: behaviour cloning, no DAgger rounds). Every rank, 64 included, gets the
same data and steps, so the ranks are compared with each other, not with the shipped
adapters (which had DAgger data and more steps). The result is a trained folder (stage 1, the
calibration inputs and lam.json shared with the source, with ``lora_r`` and this stage 2) that
``TrainedLAM`` opens like any other; the calibrated tau is the source's, not re-chosen.

Cache: ``$EDGENAV_CACHE/lora-rank/<hash>`` of the source folder's content, the rank and these
settings; the expert data is collected once for all ranks.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from edgenav.paths import cache_root
from edgenav.profile.spec import digest

RANKS = (16, 32, 64, 128, 256)
STEPS = 200
BATCH = 64
EPISODES = 40
LR = 1e-3  # the pipeline's stage-2 rate
SECONDS_PER_STEP = 0.5  # measured here: one batch of 64 at nano scale on two loaded cores


def cost_note() -> str:
    minutes = len(RANKS) * STEPS * SECONDS_PER_STEP / 60
    return (
        f"Trains adapters for r in {list(RANKS)}: {STEPS} steps of {BATCH} each on "
        f"{EPISODES} expert episodes, ~{minutes:.0f} min on this 2-core machine the first "
        "time (cached after)."
    )


def _settings(checkpoint_id: str) -> dict:
    return {"source": checkpoint_id, "steps": STEPS, "batch": BATCH, "episodes": EPISODES, "lr": LR}


def _expert_data(trained, checkpoint_id: str, lam):
    """The frontier expert's rollouts on the first train-split episodes (cached)."""
    from edgenav.env.benchmark import TRAIN_SEED, load_benchmark
    from edgenav.model.evaluate import choose_episodes, env_config
    from edgenav.train.data import ImitationBuffer, collect

    path = cache_root() / "lora-rank" / f"data-{digest(_settings(checkpoint_id))}.npz"
    if path.is_file():
        return ImitationBuffer.load(path)
    family = trained.meta.get("plan", {}).get("family")
    train = load_benchmark("train", family, TRAIN_SEED) if family else load_benchmark("train")
    episodes = choose_episodes(train, EPISODES, TRAIN_SEED)
    buffer, _ = collect(lam, train, episodes, env_config("frontier"), 1.0, 0, num_envs=20)
    buffer.save(path)
    return buffer


def adapters_folder(checkpoint: str, checkpoint_id: str, rank: int) -> Path:
    """A trained folder whose QLoRA variants carry rank-``rank`` adapters (trained now if new)."""
    from edgenav.model.trained import TrainedLAM
    from edgenav.profile.navigate import one_thread

    out = cache_root() / "lora-rank" / f"r{rank}-{digest({**_settings(checkpoint_id), 'r': rank})}"
    if (out / "lam.json").is_file():
        return out
    source = TrainedLAM.open(checkpoint)
    with one_thread():
        _train(source, checkpoint_id, rank, out)
    return out


def _train(source, checkpoint_id: str, rank: int, out: Path) -> None:
    import torch

    from edgenav.model.variants import build_variant
    from edgenav.train.imitation import CurveLog, OptimConfig, make_optimizer, train_steps

    meta = source.meta
    torch.manual_seed(rank)
    qlora = build_variant(
        "static-qlora",
        meta["arch"],
        str(source.root / "stage1.safetensors"),
        exit_layers=meta["exit_layers"],
        lora_r=rank,
    ).train()
    buffer = _expert_data(source, checkpoint_id, qlora)
    cfg = OptimConfig(lr=LR, batch=BATCH, warmup=10, log_every=25)
    opt, sched = make_optimizer(qlora, cfg, STEPS)
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    log = CurveLog(tmp)
    train_steps(
        qlora,
        buffer,
        opt,
        sched,
        range(STEPS),
        cfg,
        np.random.default_rng(rank),
        log,
        {"stage": "stage2", "round": rank},
    )
    log.close()
    _write_folder(source, qlora, rank, checkpoint_id, tmp)
    tmp.rename(out)


def _write_folder(source, qlora, rank: int, checkpoint_id: str, folder: Path) -> None:
    from safetensors.torch import save_file

    from edgenav.model.variants import is_lora_key
    from edgenav.train.imitation import trainable

    keep = {
        k: v.detach().contiguous()
        for k, v in qlora.state_dict().items()
        if is_lora_key(k) or k.startswith(("exits.", "final_head."))
    }
    save_file(keep, str(folder / "stage2.safetensors"))
    for name in ("stage1.safetensors", "calib.npz"):
        shutil.copyfile(source.root / name, folder / name)
    lora_params = sum(p.numel() for n, p in qlora.named_parameters() if is_lora_key(n))
    meta = {
        **source.meta,
        "lora_r": rank,
        "lora_training": {
            **_settings(checkpoint_id),
            "r": rank,
            "lora_params": lora_params,
            "trainable_params": sum(p.numel() for p in trainable(qlora)),
        },
    }
    (folder / "lam.json").write_text(json.dumps(meta, indent=2) + "\n")
