"""``edgenav train``: the paper's pipeline at nano scale, resumable, written as a trained folder.

1. Stage 1 (full precision): DAgger rounds on train-split episodes. Round 0 is behaviour
   cloning on the expert's own rollouts (beta = 1); later rounds execute the beta-mixture of
   expert and learner and label every visited state with the expert, the data aggregated. Each
   round trains the whole LAM with the multi-exit loss (``imitation.py``).
2. Stage 2 (QLoRA): stage 1's decoder linears quantized to NF4 (bitsandbytes, block 64, double
   quantization) and frozen; peft LoRA (r 64, alpha 16, on q and v) and the exit + final heads
   train on the aggregated data with the same loss.
3. Calibration on val: tau by the F_beta criterion (``calibrate.py``), DeeR-VLA thresholds for
   the same mean compute on the INT8 model; GPTQ/INT8 calibration inputs are expert-path states
   of the train split (round 0's data).

Resume: every phase writes its result to the work folder atomically (round buffers, round
checkpoints, a step checkpoint every ``checkpoint_every`` steps with optimizer, scheduler and
RNG state); ``resume=True`` skips what is done and continues a phase from its last checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from edgenav.env.benchmark import DEFAULT_FAMILY, load_benchmark
from edgenav.errors import EdgeNavError
from edgenav.model.checkpoint import save_checkpoint
from edgenav.model.evaluate import choose_episodes, env_config, evaluate
from edgenav.model.lam import NavLAM, build_lam
from edgenav.model.policies import make_policy
from edgenav.model.trained import TrainedLAM
from edgenav.model.variants import build_variant, is_lora_key
from edgenav.train.calibrate import (
    TauPoint,
    choose_tau,
    measure_exit_mix,
    static_for_budget,
    sweep_tau,
)
from edgenav.train.data import ImitationBuffer, collect
from edgenav.train.imitation import CurveLog, OptimConfig, make_optimizer, train_steps
from orin_emu.atomic import atomic_path, atomic_write


@dataclass(frozen=True)
class TrainPlan:
    """Everything that decides the trained weights (hashed into lam.json)."""

    seed: int = 0
    family: str = DEFAULT_FAMILY
    arch: str = "nano"
    expert: str = "frontier"  # the expert the student imitates (env.gym_env.EXPERTS)
    # DAgger mixture per round. The last is not 0: the pure learner (beta 0) got stuck in every
    # episode (mixture SR 0.0), and training on those states took val SR from 0.21 to 0.0
    betas: tuple[float, ...] = (1.0, 0.5, 0.25)
    episodes_per_round: int = 160
    # DAgger rounds with beta < 1 stop an episode after this many steps: a learner stuck in a
    # loop otherwise fills the buffer with hundreds of near-identical states (round 2 with beta 0
    # and 500-step episodes gave 79k samples, 3x the expert's, at mixture SR 0.0). assumption:
    # 200 = 1.4x the expert's mean episode (143 steps: round 0, 160 train episodes).
    dagger_max_steps: int = 200
    steps: tuple[int, ...] = (700, 500, 600)  # SGD steps after each round's data
    stage2_steps: int = 300
    val_episodes: int = 40
    calib_samples: int = 128
    num_envs: int = 32
    sizes: dict[str, tuple[int, int]] | None = None  # benchmark size overrides (tests)
    optim: OptimConfig = field(default_factory=OptimConfig)
    stage2_optim: OptimConfig = field(default_factory=lambda: OptimConfig(lr=1e-3))

    def __post_init__(self):
        if len(self.steps) != len(self.betas):
            raise EdgeNavError(f"{len(self.steps)} step counts for {len(self.betas)} rounds")
        if not all(0.0 <= b <= 1.0 for b in self.betas):
            raise EdgeNavError(f"DAgger betas {self.betas} must be in [0, 1]")
        if self.seed < 0:
            raise EdgeNavError(f"--seed {self.seed}: must be >= 0")


def _trained(key: str) -> bool:
    """A stage-2 state key that training changed: LoRA adapters and the exit / final heads."""
    return is_lora_key(key) or key.startswith(("exits.", "final_head."))


class Pipeline:
    def __init__(self, plan: TrainPlan, out_dir: Path, work_dir: Path, resume: bool = False):
        self.plan, self.out, self.work = plan, Path(out_dir), Path(work_dir)
        self.work.mkdir(parents=True, exist_ok=True)
        plan_file = self.work / "plan.json"
        text = json.dumps(asdict(plan), sort_keys=True)
        if plan_file.is_file() and resume and plan_file.read_text() != text:
            raise EdgeNavError(f"{self.work}: --resume with different training settings")
        if plan_file.is_file() and not resume:
            raise EdgeNavError(f"{self.work}: holds an earlier run; pass --resume or remove it")
        atomic_write(plan_file, text)
        self.log = CurveLog(self.work)
        self.history: dict = self._read_json("history.json", {"rounds": [], "seconds": {}})

    # ---- bookkeeping -----------------------------------------------------------------------
    def _benchmark(self, split: str):
        size = (self.plan.sizes or {}).get(split)
        return load_benchmark(split, self.plan.family, self.plan.seed, size)

    def _read_json(self, name: str, default):
        path = self.work / name
        return json.loads(path.read_text()) if path.is_file() else default

    def _note(self, key: str, value) -> None:
        self.history[key] = value
        atomic_write(self.work / "history.json", json.dumps(self.history, indent=2))

    def _timed(self, phase: str, t0: float) -> None:
        seconds = dict(self.history["seconds"])
        seconds[phase] = seconds.get(phase, 0.0) + time.perf_counter() - t0
        self._note("seconds", seconds)

    def _save_state(self, name: str, lam: NavLAM, opt, sched, rng, step: int) -> None:
        state = {
            "model": lam.state_dict(),
            "opt": opt.state_dict(),
            "sched": sched.state_dict(),
            "rng": rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "step": step,
        }
        with atomic_path(self.work / name) as tmp:
            torch.save(state, tmp)

    def _load_state(self, name: str):
        path = self.work / name
        return torch.load(path, weights_only=False) if path.is_file() else None

    def _quick_val(self, lam: NavLAM, n: int = 40) -> dict:
        """Full-depth SR / SPL on ``n`` val episodes: the progress check after each phase."""
        val = self._benchmark("val")
        eps = choose_episodes(val, min(n, len(val.episodes)), self.plan.seed)
        res = evaluate("lam", eps, val, lam=lam.eval(), policy=make_policy("none"),
                       num_envs=self.plan.num_envs, desc="val check")  # fmt: skip
        lam.train()
        s = res.summary()
        return {"success_rate": s["success_rate"], "spl": s["spl"], "episodes": s["episodes"]}

    # ---- phases ----------------------------------------------------------------------------
    def run(self) -> Path:
        torch.manual_seed(self.plan.seed)
        train = self._benchmark("train")
        lam, buffer = self.stage1(train)
        stage1 = save_checkpoint(lam, self.work / "stage1.safetensors")
        self._calibration_inputs(buffer)
        qlora = self.stage2(stage1, buffer)
        self._write_stage2(qlora)
        self.calibrate()
        self.measure_exits()
        return self.finish()

    def stage1(self, train) -> tuple[NavLAM, ImitationBuffer]:
        p = self.plan
        lam = build_lam(p.arch, seed=p.seed).train()
        order = np.random.default_rng(p.seed).permutation(len(train.episodes))
        episodes = [train.episodes[i] for i in order]
        buffer, step = ImitationBuffer.empty(), 0
        for r, (beta, n_steps) in enumerate(zip(p.betas, p.steps, strict=True)):
            done = self.work / f"stage1_round{r}.pt"
            data = self.work / f"buffer_round{r}.npz"
            if data.is_file():
                part = ImitationBuffer.load(data)
            else:  # the learner here is the one the previous round left
                t0 = time.perf_counter()
                eps = episodes[r * p.episodes_per_round : (r + 1) * p.episodes_per_round]
                if len(eps) < p.episodes_per_round:
                    raise EdgeNavError(f"train split has too few episodes for round {r}")
                cfg = env_config(p.expert)
                if beta < 1:
                    cfg = dataclasses.replace(cfg, max_episode_steps=p.dagger_max_steps)
                part, records = collect(lam, train, eps, cfg, beta, r, p.num_envs,
                                        seed=p.seed + r)  # fmt: skip
                part.save(data)
                sr = float(np.mean([x.metrics["success"] for x in records]))
                self._note("rounds", [*self.history["rounds"],
                                      {"round": r, "beta": beta, "samples": len(part),
                                       "mixture_success_rate": sr}])  # fmt: skip
                self._timed("collect", t0)
            buffer = buffer.extend([part])
            if done.is_file():
                lam.load_state_dict(self._load_state(done.name)["model"])
            else:
                self._fit(lam, buffer, n_steps, step, "stage1", r, done.name)
                self._note(
                    "val",
                    [
                        *self.history.get("val", []),
                        {"stage": "stage1", "round": r, **self._quick_val(lam)},
                    ],
                )
            step += n_steps
        self._note("stage1_samples", len(buffer))
        return lam.eval(), buffer

    def _fit(self, lam, buffer, n_steps, first, stage, r, done_name) -> None:
        """Train ``n_steps`` (resuming from this phase's step checkpoint if there is one)."""
        cfg = self.plan.optim if stage == "stage1" else self.plan.stage2_optim
        opt, sched = make_optimizer(lam, cfg, n_steps)
        rng = np.random.default_rng([self.plan.seed, r, 7 if stage == "stage2" else 1])
        tmp_name = f"{stage}_round{r}_partial.pt"
        start = 0
        partial = self._load_state(tmp_name)
        if partial is not None:
            lam.load_state_dict(partial["model"])
            opt.load_state_dict(partial["opt"])
            sched.load_state_dict(partial["sched"])
            rng.bit_generator.state = partial["rng"]
            torch.set_rng_state(partial["torch_rng"])
            start = partial["step"]
        t0 = time.perf_counter()

        def checkpoint(done_steps: int) -> None:
            self._save_state(tmp_name, lam, opt, sched, rng, done_steps - first)

        train_steps(lam, buffer, opt, sched, range(first + start, first + n_steps), cfg, rng,
                    self.log, {"stage": stage, "round": r}, on_checkpoint=checkpoint)  # fmt: skip
        self._save_state(done_name, lam, opt, sched, rng, n_steps)
        (self.work / tmp_name).unlink(missing_ok=True)
        self._timed(stage, t0)

    def _calibration_inputs(self, buffer: ImitationBuffer) -> None:
        """GPTQ / INT8 calibration inputs: expert-path states of the train split (round 0)."""
        expert = np.flatnonzero(buffer.round == 0)
        rows = np.sort(np.random.default_rng(self.plan.seed).choice(
            expert, min(self.plan.calib_samples, len(expert)), replace=False))  # fmt: skip
        with atomic_path(self.work / "calib.npz") as tmp, open(tmp, "wb") as f:
            np.savez(f, frame=buffer.frame[rows], egomap=buffer.egomap[rows], ids=buffer.ids[rows])

    def stage2(self, stage1: Path, buffer: ImitationBuffer) -> NavLAM:
        """NF4 + LoRA from stage 1; adapters and heads trained with the same loss."""
        qlora = build_variant("static-qlora", self.plan.arch, str(stage1)).train()
        done = self.work / "stage2.pt"
        if done.is_file():  # the trained part; the NF4 base is re-derived from stage 1 above
            state = self._load_state(done.name)["model"]
            qlora.load_state_dict({k: v for k, v in state.items() if _trained(k)}, strict=False)
        else:
            first = sum(self.plan.steps)
            self._fit(qlora, buffer, self.plan.stage2_steps, first, "stage2", 0, done.name)
            self._note(
                "val",
                [
                    *self.history.get("val", []),
                    {"stage": "stage2", "round": 0, **self._quick_val(qlora)},
                ],
            )
        return qlora.eval()

    def _write_stage2(self, qlora: NavLAM) -> None:
        """Adapters + heads only: the NF4 base is re-derived from stage 1 at load."""
        keep = {k: v for k, v in qlora.state_dict().items() if _trained(k)}
        from safetensors.torch import save_file

        with atomic_path(self.work / "stage2.safetensors") as tmp:
            save_file({k: v.contiguous() for k, v in keep.items()}, tmp)

    def _meta(self, tau=1.0, thresholds=None) -> dict:
        lam = build_lam(self.plan.arch)
        return {"arch": self.plan.arch, "exit_layers": list(lam.exit_layers),
                "num_layers": lam.num_layers, "tau": tau,
                "static_thresholds": thresholds or [float("inf")] * len(lam.exit_layers),
                "plan": asdict(self.plan)}  # fmt: skip

    def calibrate(self) -> None:
        meta_file = self.work / "lam.json"  # provisional (tau 1, no sweep) until this ends
        if meta_file.is_file() and "tau_sweep" in json.loads(meta_file.read_text()):
            return
        t0 = time.perf_counter()
        atomic_write(self.work / "lam.json", json.dumps(self._meta()))  # provisional
        trained = TrainedLAM.open(self.work)
        val = self._benchmark("val")
        episodes = choose_episodes(val, min(self.plan.val_episodes, len(val.episodes)),
                                   self.plan.seed)  # fmt: skip
        sweep_file = self.work / "tau_sweep.json"  # kept apart: a resumed run skips the sweep
        if sweep_file.is_file():
            points = [TauPoint(**p) for p in json.loads(sweep_file.read_text())]
            tau = choose_tau(points)
        else:
            qe = trained.model("edgenav-qe")
            tau, points = sweep_tau(qe, val, episodes, num_envs=self.plan.num_envs)
            atomic_write(sweep_file, json.dumps([vars(p) for p in points]))
        chosen = next(p for p in points if p.tau == tau)
        deer = trained.model("deer-vla")
        static = static_for_budget(deer, val, episodes, chosen.mean_layers, self.plan.num_envs)
        meta = self._meta(tau, [float(t) for t in static.thresholds])
        meta["tau_sweep"] = [p.as_dict() for p in points]
        meta["static_budget_layers"] = chosen.mean_layers
        atomic_write(self.work / "lam.json", json.dumps(meta, indent=2))
        self._timed("calibrate", t0)

    def measure_exits(self) -> None:
        """Each exit variant's measured exit mix into lam.json (skipped once there)."""
        meta_file = self.work / "lam.json"
        meta = json.loads(meta_file.read_text())
        if "exit_mix" in meta:
            return
        t0 = time.perf_counter()
        val = self._benchmark("val")
        episodes = choose_episodes(val, min(self.plan.val_episodes, len(val.episodes)),
                                   self.plan.seed)  # fmt: skip
        meta["exit_mix"] = measure_exit_mix(TrainedLAM.open(self.work), val, episodes,
                                            self.plan.num_envs)  # fmt: skip
        atomic_write(meta_file, json.dumps(meta, indent=2))
        self._timed("exit_mix", t0)

    def finish(self) -> Path:
        """Validation numbers per variant into lam.json; the four files into ``out``."""
        meta = json.loads((self.work / "lam.json").read_text())
        meta["training"] = self.history
        meta["training"]["total_seconds"] = round(sum(self.history["seconds"].values()), 1)
        self.out.mkdir(parents=True, exist_ok=True)
        for name in ("stage1.safetensors", "stage2.safetensors", "calib.npz", "curves.csv"):
            src = self.work / name
            with atomic_path(self.out / name) as tmp:
                Path(tmp).write_bytes(src.read_bytes())
        atomic_write(self.out / "lam.json", json.dumps(meta, indent=2) + "\n")
        return self.out / "lam.json"
