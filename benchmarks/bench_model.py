"""MODEL figures: nano early-exit wall time, nano exports vs torch in onnxruntime, 7B weight memory.

1. exit: CPU wall time of one nano step exiting at layer 6/12/18 vs full depth (1 thread,
   batch 1, interleaved repetitions, medians).
2. nano: every variant (+ static-qlora merged) exported with real weights; graph sizes; ORT vs
   torch on a fixed batch of env-shaped observations (max relative error, argmax agreement of
   every head). LoRA adapters get random B (std 0.02) so the adapter path is exercised.
3. 7b: every variant exported weightless at openvla-7b; emulated weight memory (orin_emu) vs
   parameter count x stored bits, per role.
4. gptq: nano LAM output error of GPTQ vs round-to-nearest (4-bit, group 128) against the FP16
   model, calibrated and evaluated on frames along expert paths in generated ObjectNav scenes.
5. train: a briefly imitation-trained nano LAM (expert actions, L_final + sum alpha_k L_exit,k)
   and what its exits then do: accuracy per head and the dee exit mixture at tau = 0.75.
Run: .venv/bin/python benchmarks/bench_model.py   (BENCH_PARTS=exit,nano,7b,gptq,train)
"""

import math
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

PARTS = os.environ.get("BENCH_PARTS", "exit,nano,7b,gptq,train").split(",")
TRAIN_STEPS = int(os.environ.get("BENCH_TRAIN_STEPS", "120"))
N_OBS = int(os.environ.get("BENCH_OBS", "100"))


def bench_exit() -> None:
    from edgenav.model.lam import build_lam, random_observations
    from edgenav.model.policies import StaticExit, make_policy

    lam = build_lam("nano")
    x = lam.prepare(random_observations(lam.config, 1))
    policies = {
        "full": make_policy("none"),
        "exit6": make_policy("dee", tau=math.log(4)),  # every head is confident enough
        "exit12": StaticExit([math.inf] * 3),  # the first comparison (head 12 vs 6) passes
    }
    times = {k: [] for k in policies}
    for _ in range(50):
        for name, policy in policies.items():
            t0 = time.perf_counter()
            lam.act(x, policy)
            times[name].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    print(f"nano step (1 thread, batch 1, median of 50): full {med['full']:.2f} ms, "
          f"exit@6 {med['exit6']:.2f} ms (ratio {med['exit6'] / med['full']:.3f}), "
          f"exit@12 {med['exit12']:.2f} ms (ratio {med['exit12'] / med['full']:.3f})")  # fmt: skip


def bench_nano(root: Path) -> None:
    from edgenav.model.export import export_variant
    from edgenav.model.lam import random_observations
    from edgenav.model.ort import OrtLAM
    from edgenav.model.variants import VARIANTS, build_variant
    from edgenav.quant import lora_layers, merge_lora

    print(f"\nnano exports, ORT vs torch on {N_OBS} observations (all 4 heads)")
    print(f"{'variant':<20}{'export s':>9}{'MiB':>7}{'max rel err':>13}{'argmax agree':>14}")
    for name in [*VARIANTS, "static-qlora+merge"]:
        variant, merge = name.removesuffix("+merge"), name.endswith("+merge")
        lam = build_variant(variant)
        g = torch.Generator().manual_seed(4)
        for _, layer in lora_layers(lam):
            torch.nn.init.normal_(layer.lora_B["default"].weight, std=0.02, generator=g)
        if merge:
            merge_lora(lam)
        out = root / f"nano-{name}"
        t0 = time.perf_counter()
        export_variant(variant, "nano", out, lam=lam, merge=merge)
        dt = time.perf_counter() - t0
        mib = sum(f.stat().st_size for f in out.glob("*.onnx")) / 2**20
        x = lam.prepare(random_observations(lam.config, N_OBS, seed=11))
        with torch.no_grad():
            ref = lam(*x)
        got = OrtLAM(out).logits(lam, *x)
        rel = float((got - ref).abs().max() / ref.abs().max())
        agree = float((got.argmax(-1) == ref.argmax(-1)).float().mean())
        print(f"{name:<20}{dt:>9.1f}{mib:>7.1f}{rel:>13.2e}{agree:>14.4f}")


def bench_7b(root: Path) -> None:
    from edgenav.model.export import build_export_model, export_variant
    from edgenav.model.memory import emulated_weight_bytes, expected_weight_bytes
    from edgenav.model.variants import VARIANTS

    print("\nopenvla-7b weightless: emulated weight memory vs params x stored bits")
    print(f"{'variant':<14}{'export s':>9}{'KiB':>8}{'params':>15}{'emulated GiB':>14}"
          f"{'expected GiB':>14}{'ratio':>9}{'decoder B/param':>17}")  # fmt: skip
    for name in VARIANTS:
        out = root / f"7b-{name}"
        t0 = time.perf_counter()
        manifest = export_variant(name, "openvla-7b", out)
        dt = time.perf_counter() - t0
        lam, flat, _ = build_export_model(name, "openvla-7b")
        expected = expected_weight_bytes(flat, lam.variant.weights, float_bytes=2)
        measured = emulated_weight_bytes(out)
        params = sum(p.numel() for p in flat.parameters())
        dec_params = sum(p.numel() for p in flat.backbone.layers.parameters())
        kib = sum(f.stat().st_size for f in manifest.parent.glob("*.onnx")) / 1024
        em, ex = sum(measured.values()), sum(expected.values())
        print(f"{name:<14}{dt:>9.1f}{kib:>8.0f}{params:>15,}{em / 2**30:>14.3f}{ex / 2**30:>14.3f}"
              f"{em / ex:>9.5f}{measured['decoder'] / dec_params:>17.4f}")  # fmt: skip


def bench_gptq(root: Path) -> None:
    from edgenav.env.episodes import EpisodeDataset, generate_dataset
    from edgenav.env.gym_env import ObjectNavEnv
    from edgenav.model.agent import expert_observations
    from edgenav.model.variants import DECODER_LINEARS, build_variant, calibration_batches
    from edgenav.quant import gptq_quantize_model

    splits = {"val": 1, "test": 1}
    paths = generate_dataset(root / "objectnav", ("apartment", "house"), splits, 6)
    frames = {s: expert_observations(ObjectNavEnv(EpisodeDataset(p)), 64, seed=1)[0]
              for s, p in paths.items()}  # fmt: skip
    ref = build_variant("fp16")
    calib = calibration_batches(ref, observations=frames["val"])
    test = calibration_batches(ref, observations=frames["test"], batch=64)[0]
    rtn = gptq_quantize_model(build_variant("fp16"), [], targets=DECODER_LINEARS, method="rtn")
    gptq = build_variant("gptq-4bit", calib=calib)
    with torch.no_grad():
        want = ref(*test)
        errs = {n: float((m(*test) - want).norm() / want.norm()) for n, m in
                (("rtn", rtn), ("gptq", gptq))}  # fmt: skip
    print(
        f"\nnano 4-bit g128, relative logit error vs FP16 on 64 expert-path test frames: "
        f"RTN {errs['rtn']:.4f}, GPTQ {errs['gptq']:.4f} (calibrated on 64 val frames)"
    )


def bench_train(root: Path) -> None:
    from edgenav.env.episodes import EpisodeDataset, generate_dataset
    from edgenav.env.gym_env import ObjectNavEnv
    from edgenav.model.agent import expert_observations
    from edgenav.model.exits import exit_weights, multi_exit_loss
    from edgenav.model.policies import make_policy
    from edgenav.model.variants import build_variant, calibration_batches

    paths = generate_dataset(
        root / "objnav-train", ("apartment", "house"), {"train": 2, "val": 1}, 12
    )
    data = {s: expert_observations(ObjectNavEnv(EpisodeDataset(paths[s])), n, seed=2)
            for s, n in (("train", 1024), ("val", 256))}  # fmt: skip
    lam = build_variant("only-dee").train()
    train = calibration_batches(lam, observations=data["train"][0], batch=16)
    labels = torch.from_numpy(data["train"][1]).split(16)
    alphas = exit_weights(lam.exit_layers, lam.num_layers)
    opt = torch.optim.AdamW([p for p in lam.parameters() if p.requires_grad], lr=1e-3)
    t0 = time.perf_counter()
    for step in range(TRAIN_STEPS):
        (pixels, ids), y = train[step % len(train)], labels[step % len(train)]
        logits = lam(pixels, ids)
        loss = multi_exit_loss(logits[:, -1], logits[:, :-1].unbind(1), y, alphas)
        opt.zero_grad()
        loss.backward()
        opt.step()
    lam.eval()
    val = calibration_batches(lam, observations=data["val"][0], batch=256)[0]
    y = torch.from_numpy(data["val"][1])
    with torch.no_grad():
        acc = (lam(*val).argmax(-1) == y[:, None]).float().mean(0).tolist()
    step = lam.act(val, make_policy("dee", tau=0.75))
    mix = {layer: float((step.exit_layer == layer).float().mean()) for layer in (6, 12, 18, 32)}
    print(
        f"\nnano imitation: {TRAIN_STEPS} steps x 16 frames in {time.perf_counter() - t0:.0f} s, "
        f"final loss {loss.item():.3f}; val accuracy per head (6/12/18/final) "
        f"{' / '.join(f'{a:.2f}' for a in acc)}; expert majority {y.bincount().max() / len(y):.2f}"
    )
    print(
        f"dee tau=0.75 on val: exit mixture {mix}, mean depth {step.exit_layer.float().mean():.1f}"
        f", accuracy {float((step.action == y).float().mean()):.2f}"
    )


def main() -> None:
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("ORIN_EMU_CACHE", str(Path(tmp) / "cache"))
        if "exit" in PARTS:
            bench_exit()
        if "nano" in PARTS:
            bench_nano(Path(tmp))
        if "7b" in PARTS:
            bench_7b(Path(tmp))
        if "gptq" in PARTS:
            bench_gptq(Path(tmp))
        if "train" in PARTS:
            bench_train(Path(tmp))


if __name__ == "__main__":
    main()
