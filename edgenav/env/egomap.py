"""An egocentric map built only from the agent's own sensors (depth, rgb, gps, compass).

Why: a reactive policy cannot search rooms it has left. Map-based ObjectNav agents (Active
Neural SLAM, SemExp; Chaplot et al. 2020) keep a top-down map accumulated from depth and pose
and hand the policy an egocentric crop of it, with a local (fine) and a global (coarse) scale
stacked as channels. This is that memory, in the episode frame Habitat's GPS and compass sensors
define (metres forward and right of the start pose; heading relative to the start), so it uses
nothing an ObjectNav challenge agent may not have: no scene geometry, no semantic sensor.

Per frame, a subsampled grid of depth pixels is lifted to 3D with the camera's intrinsics:
points in ``OBSTACLE_BAND_M`` mark cells occupied, and the colour and height of the highest point
seen in a cell are kept (so the map remembers what an object looked like: a red bed, a green
sofa, a white toilet at knee height). Free space is carved per image column: from the camera out
to the far end of the run of floor pixels that starts at the image's lower edge (the floor
within ~1.4 m ahead is below that edge, and the ray passes above it unobstructed). Cells the
agent stood on are "visited".

``crop()`` gives ``[S, S, C]`` uint8 (channel-last like Habitat images): for each scale, channels
``CHANNELS`` sampled on a grid centred on the agent with its heading up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edgenav.env.render import CameraConfig
from edgenav.errors import EdgeNavError

CHANNELS = ("explored", "obstacle", "visited", "red", "green", "blue", "height", "plan")
LAYER_CHANNELS = len(CHANNELS) - 1  # accumulated per scale; "plan" is recomputed every step
FLOOR_MAX_M = 0.08  # points below this height are floor (the floor is at 0 exactly)
OBSTACLE_BAND_M = (0.08, 1.6)  # what blocks a 0.88 m agent; higher points are lintels/wall tops
COLOUR_MAX_M = 2.0  # highest point whose colour is kept (the ceiling is at 2.5 m)
HEIGHT_SCALE_M = 2.0  # height channel: 255 = 2 m
VISITED_RADIUS_M = 0.2  # the agent's own footprint (radius 0.18 m)
PLAN_RANGE_M = 12.0  # plan channel: 255 at the frontier, falling to 0 this far (path cost) away
BUMP_AHEAD_M = 0.3  # a blocked forward step marks the map cell this far ahead as an obstacle
FULL_STEP_M = 0.245  # a forward step that moved less than this (heading unchanged) was blocked
CARVE_STEP_M = 0.1  # spacing of the free samples carved along a column's floor ray


@dataclass(frozen=True)
class EgoMapConfig:
    """Crop size and scales. Default: 32 x 32 cells at 0.2 m (6.4 m around the agent, door
    gaps 4-5 cells wide) and at 0.6 m (19.2 m, a whole apartment from anywhere in it)."""

    size: int = 32
    scales_m: tuple[float, ...] = (0.2, 0.6)
    extent_m: float = 48.0  # side of the accumulated map around the start (scenes are < 20 m)
    pixel_stride: int = 2  # every 2nd row and column of the depth image is lifted
    plan: bool = True  # compute the frontier plan (explore.py) every update

    def __post_init__(self) -> None:
        if self.size < 4 or self.size % 2:
            raise EdgeNavError(f"egomap size={self.size} must be an even number >= 4")
        if not self.scales_m or any(not 0.01 <= s <= 5.0 for s in self.scales_m):
            raise EdgeNavError(f"egomap scales_m={self.scales_m} must be in [0.01, 5] m")
        if self.pixel_stride < 1:
            raise EdgeNavError(f"egomap pixel_stride={self.pixel_stride} must be >= 1")

    @property
    def channels(self) -> int:
        return len(CHANNELS) * len(self.scales_m)


@dataclass
class _Points:
    """Lifted points of one frame, camera frame (forward, right) until ``to_episode``."""

    fwd: np.ndarray
    right: np.ndarray
    height: np.ndarray
    colour: np.ndarray
    free_fwd: np.ndarray
    free_right: np.ndarray

    def to_episode(self, fwd0: float, right0: float, theta: float) -> None:
        c, s = math.cos(theta), math.sin(theta)
        for a, b in (("fwd", "right"), ("free_fwd", "free_right")):
            p, q = getattr(self, a), getattr(self, b)
            setattr(self, a, fwd0 + p * c + q * s)
            setattr(self, b, right0 - p * s + q * c)


class _Layer:
    """One scale's accumulated map (allocentric, episode frame), kept as the uint8 planes the
    crop reads (``CHANNELS`` order) plus the float height of each cell's highest point."""

    def __init__(self, cell_m: float, extent_m: float):
        self.cell_m = cell_m
        self.n = int(math.ceil(extent_m / cell_m))
        self.half = self.n // 2
        self.planes = np.zeros((self.n + 1, self.n + 1, LAYER_CHANNELS), np.uint8)  # +1: sink
        self.height = np.full((self.n + 1, self.n + 1), -1.0, np.float32)  # -1: nothing seen
        k = int(math.ceil(VISITED_RADIUS_M / cell_m))
        rr, cc = np.mgrid[-k : k + 1, -k : k + 1]
        disk = (rr * rr + cc * cc) * cell_m**2 <= VISITED_RADIUS_M**2 + 1e-9
        self._disk = rr[disk], cc[disk]
        self.bounds = [self.n, -1, self.n, -1]  # row min/max, col min/max of what was marked

    def _grow(self, r: np.ndarray, c: np.ndarray) -> None:
        inside = r < self.n
        if inside.any():
            r, c = r[inside], c[inside]
            b = self.bounds
            self.bounds = [min(b[0], r.min()), max(b[1], r.max()),
                           min(b[2], c.min()), max(b[3], c.max())]  # fmt: skip

    def window(self, margin: int = 1) -> tuple[slice, slice]:
        """The part of the grid that holds anything (plus ``margin`` unknown cells)."""
        r0, r1, c0, c1 = self.bounds
        lo = lambda v: max(0, v - margin)  # noqa: E731
        return slice(lo(r0), min(self.n, r1 + 1 + margin)), slice(
            lo(c0), min(self.n, c1 + 1 + margin)
        )

    def index(self, fwd: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of episode-frame points; rows grow forward, cols rightward. Points off
        the grid go to the sink row/column ``n``, which always reads as unknown."""
        r = np.floor(fwd * (1 / self.cell_m)).astype(np.int64) + self.half
        c = np.floor(right * (1 / self.cell_m)).astype(np.int64) + self.half
        off = (r < 0) | (r >= self.n) | (c < 0) | (c >= self.n)
        r[off] = self.n
        c[off] = self.n
        return r, c

    def add(self, points: _Points) -> None:
        planes = self.planes
        r, c = self.index(points.fwd, points.right)
        height = points.height
        block = height <= OBSTACLE_BAND_M[1]
        planes[r[block], c[block], :2] = 255  # explored + obstacle
        higher = height > self.height[r, c]
        order = np.argsort(height[higher], kind="stable")  # later (higher) writes win
        r, c, h = r[higher][order], c[higher][order], height[higher][order]
        self.height[r, c] = h
        planes[r, c, 3:6] = points.colour[higher][order]
        planes[r, c, 6] = np.minimum(h * (255 / HEIGHT_SCALE_M), 255)
        fr, fc = self.index(points.free_fwd, points.free_right)
        planes[fr, fc, 0] = 255
        self._clear_sink()
        self._grow(np.concatenate([r, fr]), np.concatenate([c, fc]))

    def block(self, fwd: float, right: float) -> None:
        r, c = self.index(np.array([fwd]), np.array([right]))
        self.planes[r, c, :2] = 255
        self._clear_sink()

    def visit(self, fwd: float, right: float) -> None:
        r0, c0 = self.index(np.array([fwd]), np.array([right]))
        r, c = self._disk[0] + r0[0], self._disk[1] + c0[0]
        ok = (r >= 0) & (r < self.n) & (c >= 0) & (c < self.n)
        self.planes[r[ok], c[ok], 0] = 255
        self.planes[r[ok], c[ok], 2] = 255
        self._grow(r[ok], c[ok])

    def _clear_sink(self) -> None:
        self.planes[self.n, :] = 0
        self.planes[:, self.n] = 0
        self.height[self.n, :] = -1.0
        self.height[:, self.n] = -1.0

    @property
    def explored(self) -> np.ndarray:
        return self.planes[: self.n, : self.n, 0] > 0

    @property
    def obstacle(self) -> np.ndarray:
        return self.planes[: self.n, : self.n, 1] > 0

    @property
    def visited(self) -> np.ndarray:
        return self.planes[: self.n, : self.n, 2] > 0


class EgoMap:
    """The map of one episode: ``reset()``, then ``update(obs)`` after every observation."""

    def __init__(self, config: EgoMapConfig | None = None, camera: CameraConfig | None = None):
        self.config = cfg = config or EgoMapConfig()
        self.camera = cam = camera or CameraConfig()
        s = cfg.pixel_stride
        tan_h = math.tan(math.radians(cam.hfov_deg) / 2)
        tan_v = tan_h * cam.height / cam.width
        cols = np.arange(s // 2, cam.width, s)
        rows = np.arange(s // 2, cam.height, s)
        self._point_stride = 2  # obstacle points: every 2nd sampled pixel again
        self._rows, self._cols = rows, cols
        self._u = tan_h * ((cols + 0.5) * 2 / cam.width - 1)  # right per metre of depth
        self._v = tan_v * (1 - (rows + 0.5) * 2 / cam.height)  # up per metre of depth
        half = cfg.size / 2
        grid = (np.arange(cfg.size) - half + 0.5)[::-1]  # crop rows: forward is up
        self._crop_fwd = np.repeat(grid[:, None], cfg.size, 1)
        self._crop_right = np.repeat(-grid[None, :], cfg.size, 0)
        self.reset()

    def reset(self) -> None:
        self.layers = [_Layer(s, self.config.extent_m) for s in self.config.scales_m]
        self.pose: tuple[float, float, float] | None = None  # forward, right, heading
        self.plan = None  # explore.ExplorePlan of the last update (None: nothing to explore)

    def update(self, obs: dict) -> None:
        """Fold one observation (Habitat keys: depth, rgb, gps, compass) into the map."""
        missing = [k for k in ("depth", "rgb", "gps", "compass") if k not in obs]
        if missing:
            raise EdgeNavError(f"egomap needs observation keys {missing}")
        fwd0, right0 = (float(v) for v in np.asarray(obs["gps"]).reshape(2))
        theta = float(np.asarray(obs["compass"]).reshape(()))
        bumped = self._bumped(fwd0, right0, theta)
        self.pose = (fwd0, right0, theta)
        points = self._lift(np.asarray(obs["depth"])[..., 0], np.asarray(obs["rgb"]))
        points.to_episode(fwd0, right0, theta)
        for layer in self.layers:
            layer.add(points)
            layer.visit(fwd0, right0)
            if bumped:
                layer.block(fwd0 + BUMP_AHEAD_M * math.cos(theta),
                            right0 - BUMP_AHEAD_M * math.sin(theta))  # fmt: skip
        if self.config.plan:
            from edgenav.env.explore import plan_explore

            self.plan = plan_explore(self)

    def _bumped(self, fwd: float, right: float, theta: float) -> bool:
        """Odometry says a forward step was blocked: the heading did not change (no turn) and
        the position moved less than a full step. What blocked it is nearer than the camera's
        minimum depth, so the map learns of it only this way (a robot's bumper)."""
        if self.pose is None:
            return False
        f, r, t = self.pose
        return abs(theta - t) < 1e-6 and math.hypot(fwd - f, right - r) < FULL_STEP_M

    def _lift(self, depth: np.ndarray, rgb: np.ndarray) -> _Points:
        """Camera-frame points: obstacles and object tops from a sparse pixel grid, free floor
        carved along each column's ray up to the first thing standing on the floor."""
        cam = self.camera
        d = depth[self._rows][:, self._cols]
        t = cam.min_depth + d * (cam.max_depth - cam.min_depth)
        valid = (d > 0) & (d < 1)  # 0: closer than min depth or nothing; 1: clipped at max
        height = cam.camera_height + self._v[:, None] * t
        floor = valid & (height < FLOOR_MAX_M)
        # Column carve: the run of floor pixels from the image bottom up is free to its far
        # end; a column whose lowest pixels see something standing on the floor is free up to
        # that thing's face (the first non-floor pixel above the run, if it is valid).
        run = np.cumprod(floor[::-1], axis=0)[::-1].astype(bool)
        reach = np.where(run, t, 0.0).max(axis=0)
        first_above = len(self._rows) - 1 - run.sum(axis=0)  # row just above the floor run
        cols = np.arange(t.shape[1])
        above = np.clip(first_above, 0, None)
        blocked = (first_above >= 0) & valid[above, cols]
        reach = np.where(blocked, np.maximum(reach, t[above, cols] - CARVE_STEP_M), reach)
        steps = np.arange(0.5 * CARVE_STEP_M, cam.max_depth, CARVE_STEP_M)
        carve = steps[None, :] < reach[:, None]
        free_p = np.broadcast_to(steps, carve.shape)[carve]
        free_q = (self._u[:, None] * steps[None, :])[carve]
        k = self._point_stride
        sub = (valid & (height >= OBSTACLE_BAND_M[0]) & (height <= COLOUR_MAX_M))[::k, ::k]
        tk = t[::k, ::k]
        rgb_sub = rgb[self._rows[::k]][:, self._cols[::k]]
        return _Points(
            fwd=tk[sub],
            right=(self._u[None, ::k] * tk)[sub],
            height=height[::k, ::k][sub],
            colour=rgb_sub[sub],
            free_fwd=free_p,
            free_right=free_q,
        )

    def crop(self) -> np.ndarray:
        """[S, S, C] uint8: every scale's channels around the agent, heading up."""
        fwd0, right0, theta = self.pose
        c, s = math.cos(theta), math.sin(theta)
        fine = self.layers[0]
        out = []
        for layer in self.layers:
            p = self._crop_fwd * layer.cell_m
            q = self._crop_right * layer.cell_m
            fwd, right = fwd0 + p * c + q * s, right0 - p * s + q * c
            r, col = layer.index(fwd, right)
            out.append(layer.planes[r, col])
            out.append(self._plan_channel(*fine.index(fwd, right))[..., None])
        return np.concatenate(out, axis=-1)

    def _plan_channel(self, r: np.ndarray, c: np.ndarray) -> np.ndarray:
        if self.plan is None or self.plan.look:
            return np.zeros(r.shape, np.uint8)
        d = self.plan.at_cells(r, c)
        value = np.clip(1.0 - d / PLAN_RANGE_M, 0.0, 1.0) * 254 + 1  # 1..255 where reachable
        return np.where(np.isfinite(d), value, 0).astype(np.uint8)
