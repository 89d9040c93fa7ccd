"""The navigation benchmark the LAM is trained and judged on: one scene family, three splits.

Scenes are generated (``episodes.generate_dataset``) into the cache on first use, keyed by
family and seed, so a seed names the same scenes and episodes everywhere. Splits use disjoint
scenes; the test split of another seed is a fresh set of unseen scenes again.

Sizes: the training split needs many scenes (an imitation learner generalises across scenes,
not episodes), val only enough to choose tau and thresholds, test enough for 300+ episodes.
"""

from __future__ import annotations

from pathlib import Path

from edgenav.env.episodes import SPLITS, EpisodeDataset, generate_dataset
from edgenav.env.floorplan import get_family
from edgenav.errors import EdgeNavError
from edgenav.paths import cache_root

DEFAULT_FAMILY = "apartment"  # the family trained on; the others test cross-scene transfer
TRAIN_SEED = 0  # the scenes the shipped checkpoints were trained on
SPLIT_SIZES = {"train": (120, 20), "val": (8, 25), "test": (10, 40)}  # scenes, episodes/scene


def benchmark_path(
    split: str,
    family: str = DEFAULT_FAMILY,
    seed: int = TRAIN_SEED,
    size: tuple[int, int] | None = None,
) -> Path:
    """The split's episode file (generated into the cache the first time it is asked for).

    ``size`` (scenes, episodes per scene) overrides ``SPLIT_SIZES`` (tests use small ones);
    the same scene seeds are used, so a small split is a prefix of the scenes of a big one."""
    if split not in SPLITS:
        raise EdgeNavError(f"unknown split {split!r} (known: {', '.join(SPLITS)})")
    get_family(family)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise EdgeNavError(f"seed={seed!r} must be an integer >= 0")
    scenes, per_scene = size or SPLIT_SIZES[split]
    if scenes < 1 or per_scene < 1:
        raise EdgeNavError(f"benchmark size {size}: scenes and episodes must be >= 1")
    name = f"bench-{family}-seed{seed}" + ("" if size is None else f"-{scenes}x{per_scene}")
    root = cache_root() / "objectnav" / name
    path = root / f"{split}.json.gz"
    if not path.is_file():
        generate_dataset(root, (family,), {split: scenes}, per_scene, seed=seed)
    return path


def load_benchmark(
    split: str,
    family: str = DEFAULT_FAMILY,
    seed: int = TRAIN_SEED,
    size: tuple[int, int] | None = None,
) -> EpisodeDataset:
    return EpisodeDataset(benchmark_path(split, family, seed, size))


__all__ = ["DEFAULT_FAMILY", "SPLIT_SIZES", "TRAIN_SEED", "benchmark_path", "load_benchmark"]
