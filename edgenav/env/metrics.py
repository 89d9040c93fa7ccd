"""Habitat-lab's navigation measures (``habitat/tasks/nav/nav.py``), formula for formula.

Each measure has ``reset_metric(nav, measures)`` / ``update_metric(nav, measures)`` and a
``metric`` value, as in habitat-lab; ``measures`` gives access to the ones it depends on, so
they are updated in dependency order. ``nav`` is anything with ``position`` ((x, z) tuple),
``is_stop_called``, ``collided`` (last action) and ``distance_to_goal()`` (metres to the
nearest view point of the goal category) — ``episodes.EpisodeSim`` is one.

- DistanceToGoal d_t: geodesic distance to the nearest view point.
- Success: 1 if STOP was called and d_T < 0.1 m.
- SPL: Success * d_0 / max(d_0, p), p = sum of the Euclidean displacements actually made.
- SoftSPL: max(0, 1 - d_T / d_0) * d_0 / max(d_0, p) (no STOP needed).
- Steps (every action, STOP included) and Collisions (count of colliding actions).
"""

from __future__ import annotations

import math
from typing import Protocol

SUCCESS_DISTANCE_M = 0.1


class NavState(Protocol):
    position: tuple[float, float]
    is_stop_called: bool
    collided: bool

    def distance_to_goal(self) -> float: ...


class DistanceToGoal:
    uuid = "distance_to_goal"

    def reset_metric(self, nav: NavState, measures: dict) -> None:
        self.update_metric(nav, measures)

    def update_metric(self, nav: NavState, measures: dict) -> None:
        self.metric = nav.distance_to_goal()


class Success:
    uuid = "success"

    def __init__(self, success_distance: float = SUCCESS_DISTANCE_M):
        self.success_distance = success_distance

    def reset_metric(self, nav: NavState, measures: dict) -> None:
        self.update_metric(nav, measures)

    def update_metric(self, nav: NavState, measures: dict) -> None:
        d = measures[DistanceToGoal.uuid].metric
        self.metric = 1.0 if nav.is_stop_called and d < self.success_distance else 0.0


class SPL:
    """Success weighted by (normalised inverse) path length."""

    uuid = "spl"

    def reset_metric(self, nav: NavState, measures: dict) -> None:
        self._previous_position = nav.position
        self._start_end_episode_distance = measures[DistanceToGoal.uuid].metric
        self._agent_episode_distance = 0.0
        self.update_metric(nav, measures)

    def _path_ratio(self, nav: NavState) -> float:
        pos = nav.position
        self._agent_episode_distance += math.dist(pos, self._previous_position)
        self._previous_position = pos
        d0 = self._start_end_episode_distance
        return d0 / max(d0, self._agent_episode_distance) if d0 > 0 else 1.0

    def update_metric(self, nav: NavState, measures: dict) -> None:
        self.metric = measures[Success.uuid].metric * self._path_ratio(nav)


class SoftSPL(SPL):
    """SPL with soft success max(0, 1 - d_T / d_0) instead of Success."""

    uuid = "soft_spl"

    def update_metric(self, nav: NavState, measures: dict) -> None:
        d0 = self._start_end_episode_distance
        d = measures[DistanceToGoal.uuid].metric
        soft = max(0.0, 1.0 - d / d0) if d0 > 0 else 1.0
        self.metric = soft * self._path_ratio(nav)


class Steps:
    uuid = "num_steps"

    def reset_metric(self, nav: NavState, measures: dict) -> None:
        self.metric = 0

    def update_metric(self, nav: NavState, measures: dict) -> None:
        self.metric += 1


class Collisions:
    uuid = "collisions"

    def reset_metric(self, nav: NavState, measures: dict) -> None:
        self.metric = 0

    def update_metric(self, nav: NavState, measures: dict) -> None:
        self.metric += int(nav.collided)


# Registry in dependency order (a measure only reads those before it).
MEASURES = {m.uuid: m for m in (DistanceToGoal, Success, SPL, SoftSPL, Steps, Collisions)}


class Measurements:
    """The measures of one episode, reset and updated together (habitat's task.measurements)."""

    def __init__(self, names: tuple[str, ...] = tuple(MEASURES)):
        self.measures = {name: MEASURES[name]() for name in MEASURES if name in names}

    def reset(self, nav: NavState) -> None:
        for m in self.measures.values():
            m.reset_metric(nav, self.measures)

    def update(self, nav: NavState) -> None:
        for m in self.measures.values():
            m.update_metric(nav, self.measures)

    def as_dict(self) -> dict[str, float]:
        return {name: m.metric for name, m in self.measures.items()}
