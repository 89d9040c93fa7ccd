"""Cells and units of work: what a study runs, split so that no number depends on who runs it.

A *cell* is one row of a study: an ``EvalSpec`` (which trained model navigates which episodes,
with which exit rule) and the ``EmuSpec`` s that price its steps (the target architecture on the
chosen Jetson, and the nano the agent really is). A cell's work is split into units:

- ``EvalUnit``: the cell's variant on one seed's chunk of ``CHUNK`` consecutive episodes of the
  seeded episode list, always with as many env slots and one torch thread. Its result depends
  only on the unit, never on the process, pool worker or Dask worker that runs it, nor on the
  other chunks, so a resumed or distributed run adds up to the same numbers.
- ``EmuUnit``: one emulation of a seed's whole depth trace (the exit layer of every step, in
  episode order) on one ``EmuSpec``; the emulator is seeded by the seed.

Units are named by a hash of everything that decides them (``key``), which is also their file
name in the results folder and what deduplicates them across the cells of a sweep.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field

CHUNK = 20  # episodes per unit, and its env slots (a fixed batch keeps results exact)
DEFAULT_SEEDS = (11,)  # the test seed of the training issue's claims
TARGET_ARCH = "openvla-7b"  # the paper's model
NANO = "nano"  # the trained-size LAM that actually navigates
TARGET_PROFILE = "jetson-agx-orin-32gb"  # the paper's board


def digest(obj) -> str:
    """A short stable hash of a JSON-able description."""
    text = json.dumps(obj, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class EvalSpec:
    """Everything that decides a variant's navigation (and so its depth trace)."""

    variant: str
    checkpoint: str  # trained LAM folder
    checkpoint_id: str  # content hash of that folder (a retrained folder is another run)
    family: str
    episodes: int  # per seed
    split: str = "test"
    tau: float | None = None  # None: the calibrated tau
    exits: tuple[int, ...] | None = None  # exit layers the policy may use (None: all trained)
    chunk: int = CHUNK  # episodes per unit and env slots

    @property
    def chunks(self) -> int:
        return math.ceil(self.episodes / self.chunk)

    def units(self, seeds) -> list[EvalUnit]:
        return [EvalUnit(self, s, c) for s in seeds for c in range(self.chunks)]


@dataclass(frozen=True)
class EmuSpec:
    """Everything that decides how a depth trace is priced (``edgenav emulate``'s options)."""

    arch: str = TARGET_ARCH
    profile: str = TARGET_PROFILE
    power_mode: str | None = None
    runtime: str = "tensorrt"
    cpu_load: float = 0.0
    ambient_c: float | None = None
    cooling: str | None = None
    clock_cap: float = 1.0
    nf4_kernel: str = "bnb"


@dataclass(frozen=True)
class EvalUnit:
    spec: EvalSpec
    seed: int
    chunk: int

    @property
    def span(self) -> tuple[int, int]:
        start = self.chunk * self.spec.chunk
        return start, min(start + self.spec.chunk, self.spec.episodes)

    @property
    def key(self) -> str:
        start, stop = self.span  # the chunk's own episodes, not how many the run has
        spec = {k: v for k, v in asdict(self.spec).items() if k != "episodes"}
        size = dataset_size(self.spec.split, self.spec.episodes)
        return "eval-" + digest({**spec, "seed": self.seed, "span": [start, stop], "size": size})


@dataclass(frozen=True)
class EmuUnit:
    eval: EvalSpec
    emu: EmuSpec
    seed: int

    @property
    def key(self) -> str:
        return "emu-" + digest(
            {"eval": asdict(self.eval), "emu": asdict(self.emu), "seed": self.seed}
        )


@dataclass(frozen=True)
class Cell:
    """One row of a study: a label, its parameters, the navigation and the pricings."""

    label: str
    eval: EvalSpec
    emus: tuple[EmuSpec, ...]  # the first is the target; the rest are priced beside it
    params: dict = field(default_factory=dict, compare=False, hash=False)

    def emu_units(self, seeds) -> list[EmuUnit]:
        return [EmuUnit(self.eval, e, s) for e in self.emus for s in seeds]


def folder_id(root) -> str:
    """Content hash of a trained LAM folder (what a unit computed from it depends on)."""
    from pathlib import Path

    from edgenav.model.trained import FILES

    h = hashlib.sha256()
    for name in FILES:
        h.update((Path(root) / name).read_bytes())
    return h.hexdigest()[:16]


def dataset_size(split: str, episodes: int) -> tuple[int, int] | None:
    """Benchmark size for ``episodes`` per seed: the standard split while it has enough, else
    more scenes of the same seed (the standard split is a prefix of those scenes)."""
    from edgenav.env.benchmark import SPLIT_SIZES

    scenes, per_scene = SPLIT_SIZES[split]
    if episodes <= scenes * per_scene:
        return None
    return math.ceil(episodes / per_scene), per_scene
