"""The expert: habitat-sim's GreedyGeodesicFollower scoring, on the view-point field.

Each step it tries the motion primitives [LEFT]*n + [FORWARD] and [RIGHT]*n + [FORWARD] for
n * 30 deg < 180 deg, simulating them with the same motion function the env uses, and scores
each by

    (geo_before - geo_after) / step - 0.0125 n - 0.25 collided - 0.05 (clearance after < 0.2 m)

keeping the best above -0.25 (habitat-sim's starting best); the first action of the best
primitive is returned. Clearance is measured to the navigable area's edge, as habitat-sim's
``distance_to_closest_obstacle`` on the eroded navmesh. It stops once the geodesic distance to
the nearest view point is below ``goal_radius`` (0.09 m: inside Success's 0.1 m, not habitat's
0.1875 m default, which would stop outside the success region). Thrashing guard: after 16
alternating LEFT/RIGHT actions the whole chosen primitive is replayed. If no primitive beats
-0.25 (habitat-sim raises there) the best one is taken anyway so that an episode never aborts.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from edgenav.env.geodesic import distance_at
from edgenav.env.scene import (
    FORWARD_STEP_M,
    MOVE_FORWARD,
    STOP,
    TURN_LEFT,
    TURN_RAD,
    TURN_RIGHT,
    Scene,
    move_forward,
    turn,
)

GOAL_RADIUS_M = 0.09
CLEARANCE_M = 0.2
THRASH_WINDOW = 16


def primitives(turn_rad: float = TURN_RAD) -> list[tuple[int, ...]]:
    """[FORWARD], then [LEFT]*n + [FORWARD] and [RIGHT]*n + [FORWARD] for n * turn < 180 deg."""
    out = [(MOVE_FORWARD,)]
    n = 1
    while n * turn_rad < math.pi - 1e-9:
        out += [(TURN_LEFT,) * n + (MOVE_FORWARD,), (TURN_RIGHT,) * n + (MOVE_FORWARD,)]
        n += 1
    return out


class GreedyGeodesicFollower:
    """Oracle policy on one goal field: ``next_action(x, z, yaw) -> action``.

    ``lookup`` (world x, z -> metres; default: ``distance`` on the scene's grid) lets the same
    scoring follow a field kept elsewhere, e.g. the frontier expert's on the agent's own map.
    """

    def __init__(
        self,
        scene: Scene,
        distance: np.ndarray,
        goal_radius: float = GOAL_RADIUS_M,
        lookup: Callable[[float, float], float] | None = None,
        collision_penalty: float = 0.25,
    ):
        self.scene, self.distance, self.goal_radius = scene, distance, goal_radius
        self.lookup = lookup
        self.collision_penalty = collision_penalty  # habitat-sim's 0.25
        self.primitives = primitives()
        self.reset()

    def reset(self) -> None:
        self._history: list[int] = []
        self._queue: list[int] = []

    def _geo(self, x: float, z: float) -> float:
        if self.lookup is not None:
            return self.lookup(x, z)
        return distance_at(self.distance, self.scene, x, z)

    def _score(self, prim: tuple[int, ...], x: float, z: float, yaw: float, before: float):
        for a in prim[:-1]:
            yaw = turn(yaw, a)
        nx, nz, collided = move_forward(self.scene, x, z, yaw)
        edge = self.scene.edge_clearance(nx, nz)
        n = len(prim) - 1
        after = self._geo(nx, nz)
        return (
            (before - after) / FORWARD_STEP_M
            - 0.0125 * n
            - self.collision_penalty * collided
            - 0.05 * (edge < CLEARANCE_M)
        )

    def next_action(self, x: float, z: float, yaw: float) -> int:
        if self._queue:
            return self._record(self._queue.pop(0))
        before = self._geo(x, z)
        if before < self.goal_radius:
            return self._record(STOP)
        return self.move_action(x, z, yaw, before)

    def move_action(self, x: float, z: float, yaw: float, before: float | None = None) -> int:
        """The first action of the best motion primitive (never STOP)."""
        if self._queue:
            return self._record(self._queue.pop(0))
        before = self._geo(x, z) if before is None else before
        scores = np.nan_to_num([self._score(p, x, z, yaw, before) for p in self.primitives],
                               nan=-np.inf)  # fmt: skip
        if not np.isfinite(scores).any():  # off every field (a learner drove here): look
            return self._record(TURN_LEFT)
        best = self.primitives[int(np.argmax(scores))]  # first maximum, as a strict ">" scan
        if self._thrashing():
            self._queue = list(best[1:])
        return self._record(best[0])

    def _thrashing(self) -> bool:
        h = self._history[-THRASH_WINDOW:]
        return (
            len(h) == THRASH_WINDOW
            and all(a in (TURN_LEFT, TURN_RIGHT) for a in h)
            and all(a != b for a, b in zip(h, h[1:], strict=False))
        )

    def _record(self, action: int) -> int:
        self._history.append(action)
        return action


def run_expert(sim, follower: GreedyGeodesicFollower | None = None) -> dict[str, float]:
    """Play one ``episodes.EpisodeSim`` to the end with the expert; returns its metrics."""
    follower = follower or GreedyGeodesicFollower(sim.scene, sim.field.distance)
    follower.reset()
    while not sim.done:
        sim.step(follower.next_action(*sim.position, sim.yaw))
    return sim.metrics
