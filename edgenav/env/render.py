"""A 2.5D raycaster in numpy: RGB, planar depth and instance ids with Habitat's conventions.

The world is vertical segments (walls, furniture sides) extruded over a height band, plus a
floor at y=0 and a ceiling. One ray per image column meets every segment at once (a closed-form
ray/segment intersection over [W, S] arrays); the K nearest hits per column are kept and each
pixel row takes the first hit whose height band its ray crosses at that distance. A ray that
crosses a footprint's boundary twice (in above a low sofa, out below its top) sees the top face,
so low furniture looks solid from above. Rays are parametrised as ``forward + u * right`` so the
intersection parameter *is* the planar z-depth Habitat reports.

Coordinates as Habitat: y up, forward is -z; yaw theta about +y gives heading
(-sin theta, -cos theta) in (x, z) and right (cos theta, -sin theta).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgenav.errors import EdgeNavError

SHADE_LEVELS = 64  # distance shading is quantised so RGB is one palette lookup per pixel
SHADE_FAR_M = 8.0  # distance at which shading reaches its darkest level
SHADE_MIN = 0.35  # brightness kept at SHADE_FAR_M
FACE_SHADE = 0.8  # horizontal faces (tops of low furniture) are drawn a little darker


@dataclass(frozen=True)
class CameraConfig:
    """Habitat ObjectNav camera (objectnav_hm3d.yaml) at a lower default resolution."""

    width: int = 160
    height: int = 120
    hfov_deg: float = 79.0
    camera_height: float = 0.88
    min_depth: float = 0.5
    max_depth: float = 5.0
    normalize_depth: bool = True
    max_layers: int = 8  # K nearest hits kept per column (furniture in front of walls)

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise EdgeNavError(f"camera resolution {self.width}x{self.height} must be positive")
        if not 0.0 < self.hfov_deg < 180.0:
            raise EdgeNavError(f"camera hfov_deg={self.hfov_deg} must be in (0, 180)")
        if not 0.0 <= self.min_depth < self.max_depth:
            raise EdgeNavError(f"camera depth range [{self.min_depth}, {self.max_depth}] is empty")
        if self.max_layers < 1:
            raise EdgeNavError(f"camera max_layers={self.max_layers} must be >= 1")


@dataclass
class Geometry:
    """What the raycaster needs from a scene, as plain arrays (built once per scene).

    segments [S, 4] (x0, z0, x1, z1); instance_ids [S] (ids >= 1, 0 means no geometry as in
    scene.py); bands [S, 2] (y_lo, y_hi); colours [N + 1, 3] uint8 indexed by instance id.
    Floor and ceiling have colours but semantic id 0 (unannotated, as in HM3D).
    """

    segments: np.ndarray
    instance_ids: np.ndarray
    bands: np.ndarray
    colours: np.ndarray
    ceiling_height: float | None = 2.5  # None: open sky, i.e. no geometry above the walls
    floor_colour: tuple[int, int, int] = (150, 130, 110)
    ceiling_colour: tuple[int, int, int] = (225, 225, 230)

    def __post_init__(self) -> None:
        self.segments = np.asarray(self.segments, dtype=np.float64).reshape(-1, 4)
        self.instance_ids = np.asarray(self.instance_ids, dtype=np.int32).reshape(-1)
        self.bands = np.asarray(self.bands, dtype=np.float64).reshape(-1, 2)
        self.colours = np.asarray(self.colours, dtype=np.uint8).reshape(-1, 3)
        n = len(self.segments)
        if len(self.instance_ids) != n or len(self.bands) != n:
            raise EdgeNavError(
                f"geometry: {n} segments but {len(self.instance_ids)} instance ids "
                f"and {len(self.bands)} height bands"
            )
        if n and (self.instance_ids.min() < 1 or self.instance_ids.max() >= len(self.colours)):
            raise EdgeNavError(
                f"geometry: instance ids span [{self.instance_ids.min()}, "
                f"{self.instance_ids.max()}] but ids must be >= 1 with {len(self.colours)} colours"
            )

    @classmethod
    def from_scene(cls, scene) -> Geometry:
        """Adapter from ``edgenav.env.scene.Scene`` (instance ``i`` has id ``i + 1``)."""
        colours = np.zeros((len(scene.instances) + 1, 3), np.uint8)
        for inst in scene.instances:
            colours[inst.id] = inst.color
        return cls(
            segments=scene.segments,
            instance_ids=scene.seg_instance,
            bands=np.asarray(scene.seg_y) - scene.floor_y,
            colours=colours,
            ceiling_height=scene.ceiling_y - scene.floor_y,
        )


class Raycaster:
    """Renders rgb/depth/semantic for a camera pose in one scene; per-scene work is done once.

    Per column, a hit covers a contiguous range of rows, so a column splits into at most
    2K + 2 runs of rows that see the same surface. Every surface's planar depth is
    ``a + b / v`` for the row's slope v: a wall face at t is (t, 0); floor, ceiling and
    horizontal box faces at relative height e are (0, e). Runs are classified on small
    [W, runs, K] arrays and only then expanded to pixels, so the per-pixel work does not grow
    with K.
    """

    def __init__(self, geometry: Geometry, camera: CameraConfig | None = None):
        self.geometry = geometry
        self.camera = cam = camera or CameraConfig()
        self.tan_h = np.tan(np.radians(cam.hfov_deg) / 2)
        self.tan_v = self.tan_h * cam.height / cam.width  # square pixels
        self.u = self.tan_h * ((np.arange(cam.width) + 0.5) * 2 / cam.width - 1)
        self.v = self.tan_v * (1 - (np.arange(cam.height) + 0.5) * 2 / cam.height)
        # 1 / v per row; a row exactly on the horizon (odd heights) never meets floor/ceiling.
        with np.errstate(divide="ignore"):
            self.inv_v = np.where(self.v == 0, 1e30, 1 / self.v).astype(np.float32)[:, None]
        self.horizon = int(np.floor(cam.height / 2 - 0.5)) + 1  # first row looking down
        self._prepare_segments()
        self._prepare_palette()

    def _prepare_segments(self) -> None:
        g, h = self.geometry, self.camera.camera_height
        self.ax, self.az = g.segments[:, 0].copy(), g.segments[:, 1].copy()
        self.ex, self.ez = g.segments[:, 2] - self.ax, g.segments[:, 3] - self.az
        # Per-segment tables get one extra dummy entry (id 0, empty band) for "no hit".
        self.dummy = len(g.segments)
        self.seg_ids = np.append(g.instance_ids, 0)
        # Band edges relative to the camera: a ray of slope v at depth t is at height h + v t.
        self.rel_lo = np.append(g.bands[:, 0] - h, np.inf)
        self.rel_hi = np.append(g.bands[:, 1] - h, -np.inf)
        ceiling = np.inf if g.ceiling_height is None else g.ceiling_height
        self.full_height = (self.rel_lo <= -h) & (self.rel_hi >= ceiling - h)
        self.rel_ceiling = ceiling - h
        n = len(g.colours)  # palette slots: instance ids, then floor (n), ceiling (n + 1)
        self.floor_slot, self.ceiling_slot = n, n + 1

    def _prepare_palette(self) -> None:
        """Slots: instance ids, floor, ceiling; then the same again, darker, for horizontal
        box faces (so a sofa's top reads apart from its front). Each slot has SHADE_LEVELS."""
        levels = np.arange(SHADE_LEVELS) / (SHADE_LEVELS - 1)
        shade = 1.0 - (1.0 - SHADE_MIN) * levels
        g = self.geometry
        colours = np.vstack([g.colours, [g.floor_colour, g.ceiling_colour]]).astype(np.float64)
        colours = np.vstack([colours, colours * FACE_SHADE])
        self.palette = (colours[:, None, :] * shade[None, :, None]).round().astype(np.uint8)
        self.palette = self.palette.reshape(-1, 3)
        ids = np.concatenate([np.arange(len(g.colours)), [0, 0]]).astype(np.int32)
        self.face_slot_offset = len(ids)
        self.slot_semantic = np.concatenate([ids, ids])

    def _hits(self, x: float, z: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """Planar depth [W, S'] of every column's ray on every segment in view (inf = miss).

        Ray p + t (f + u r) meets segment a + s e where t = (w x e) / (d x e) and
        s = (w x d) / (d x e), w = a - p; with d = f + u r every term is affine in u.
        """
        fx, fz, rx, rz = -np.sin(yaw), -np.cos(yaw), np.cos(yaw), -np.sin(yaw)
        wx, wz, ex, ez = self.ax - x, self.az - z, self.ex, self.ez
        # Cull segments wholly behind the camera or wholly outside one side of the frustum.
        f0, s0 = wx * fx + wz * fz, wx * rx + wz * rz
        f1, s1 = f0 + self.ex * fx + self.ez * fz, s0 + self.ex * rx + self.ez * rz
        l0, l1 = self.tan_h * f0, self.tan_h * f1
        out = ((f0 <= 0) & (f1 <= 0)) | ((s0 < -l0) & (s1 < -l1)) | ((s0 > l0) & (s1 > l1))
        idx = np.flatnonzero(~out)
        wx, wz, ex, ez = wx[idx], wz[idx], ex[idx], ez[idx]
        u = self.u[:, None]
        den = (fx * ez - fz * ex) + u * (rx * ez - rz * ex)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / den
            t = (wx * ez - wz * ex) * inv
            s = ((wx * fz - wz * fx) + u * (wx * rz - wz * rx)) * inv
        t[~((t > 1e-6) & (s >= 0) & (s <= 1))] = np.inf
        return t, idx

    def _layers(self, t: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """K nearest hits per column, sorted: depth [W, K] and segment index [W, K].

        Hits behind a column's first floor-to-ceiling face are never seen: they are dropped,
        and so are layers no column uses, which keeps K small for the per-pixel work.
        """
        k = min(self.camera.max_layers, t.shape[1])
        if k == 0:  # nothing in view: one empty layer on the dummy segment
            return np.full((len(self.u), 1), np.inf), np.full((len(self.u), 1), self.dummy)
        cols = np.arange(t.shape[0])[:, None]
        if k < t.shape[1]:
            order = np.argpartition(t, k - 1, axis=1)[:, :k]
        else:
            order = np.broadcast_to(np.arange(k), t.shape)
        tk = t[cols, order]
        srt = np.argsort(tk, axis=1)
        tk, seg = tk[cols, srt], idx[order[cols, srt]]
        full = self.full_height[seg] & np.isfinite(tk)
        last = np.where(full.any(axis=1), full.argmax(axis=1), np.isfinite(tk).sum(axis=1) - 1)
        used = max(1, int(last.max()) + 1)
        tk = tk[:, :used]
        tk[np.arange(used)[None, :] > last[:, None]] = np.inf
        return tk, seg[:, :used]

    def render(self, x: float, z: float, yaw: float) -> dict[str, np.ndarray]:
        """Observations at camera position (x, z) and yaw: Habitat keys, dtypes and shapes."""
        planar, slot = self._compose(*self._layers(*self._hits(x, z, yaw)))
        return {
            "rgb": self._shade(planar, slot),
            "depth": self._depth(planar)[..., None],
            "semantic": self.slot_semantic[slot][..., None],
        }

    def _row_ranges(self, tk: np.ndarray, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows [r0, r1) whose ray is inside each hit's band (v_lo <= v_row <= v_hi)."""
        H = len(self.v)
        with np.errstate(divide="ignore", invalid="ignore"):
            v_lo, v_hi = self.rel_lo[seg] / tk, self.rel_hi[seg] / tk
            r0 = np.ceil((1 - v_hi / self.tan_v) * H / 2 - 0.5)
            r1 = np.floor((1 - v_lo / self.tan_v) * H / 2 - 0.5) + 1
        r0, r1 = np.clip(r0, 0, H), np.clip(r1, 0, H)
        empty = ~np.isfinite(tk) | (r1 <= r0)
        r0[empty] = r1[empty] = H
        return r0.astype(np.int64), r1.astype(np.int64)

    def _compose(self, tk: np.ndarray, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel, the first layer whose band the row's ray crosses; floor/ceiling otherwise."""
        H, W = len(self.v), tk.shape[0]
        r0, r1 = self._row_ranges(tk, seg)
        horizon = np.full((W, 1), self.horizon)
        bounds = np.sort(np.concatenate([r0, r1, horizon], axis=1), axis=1)  # [W, 2K + 1]
        start = np.concatenate([np.zeros((W, 1), np.int64), bounds], axis=1)  # run starts
        a, b, slot = self._classify_runs(start, tk, seg, r0, r1)
        # Expand runs to pixels: a row's run index is the number of bounds at or above it.
        R = start.shape[1]
        cols = np.arange(W)[:, None]
        marks = np.bincount((bounds * W + cols).ravel(), minlength=(H + 1) * W)[: H * W]
        run = np.cumsum(marks.reshape(H, W), axis=0) + np.arange(W) * R
        planar = a.ravel()[run] + b.ravel()[run] * self.inv_v
        return planar, slot.ravel()[run]

    def _classify_runs(self, start, tk, seg, r0, r1):
        """(a, b, palette slot) per run [W, R]; depth of a row in the run is a + b / v."""
        W = tk.shape[0]
        srow = np.minimum(start, len(self.v) - 1)
        v = self.v[srow]  # [W, R] slope of each run's first row
        cov = (r0[:, None, :] <= start[..., None]) & (start[..., None] < r1[:, None, :])
        any_cov = cov.any(axis=2)
        k = np.where(any_cov, cov.argmax(axis=2), 0)
        cols = np.arange(W)[:, None]
        t_k, s_k = tk[cols, k], seg[cols, k]
        # A covering hit that leaves a footprint entered outside the band sees its top/bottom.
        t_in = self._entered(tk, seg)[cols, k]
        edge = np.where(v < 0, self.rel_hi[s_k], self.rel_lo[s_k])
        with np.errstate(divide="ignore", invalid="ignore"):
            t_face = edge / v
        face = any_cov & np.isfinite(t_in) & (t_face >= t_in) & (t_face <= t_k)
        up = v >= 0
        bg_b = np.where(up, self.rel_ceiling, -self.camera.camera_height)
        a = np.where(any_cov & ~face, t_k, 0.0).astype(np.float32)
        b = np.where(face, edge, np.where(any_cov, 0.0, bg_b)).astype(np.float32)
        bg_slot = np.where(up, self.ceiling_slot, self.floor_slot)
        slot = np.where(any_cov, self.seg_ids[s_k] + face * self.face_slot_offset, bg_slot)
        slot = slot.astype(np.int32)
        return a, b, slot

    def _entered(self, tk: np.ndarray, seg: np.ndarray) -> np.ndarray:
        """[W, K]: depth of the latest earlier hit on the same instance (-inf if none)."""
        K = tk.shape[1]
        ids = self.seg_ids[seg]
        earlier = np.tril(np.ones((K, K), bool), -1)  # earlier[k, j]: hit j comes before hit k
        same = (ids[:, :, None] == ids[:, None, :]) & earlier & np.isfinite(tk)[:, None, :]
        return np.where(same, tk[:, None, :], -np.inf).max(axis=2)

    def _depth(self, planar: np.ndarray) -> np.ndarray:
        """Habitat DepthSensor: clip to [min, max] then normalise; no geometry reads 0."""
        cam = self.camera
        d = np.clip(planar, cam.min_depth, cam.max_depth)
        d = np.where(np.isfinite(planar), d, cam.min_depth)
        if cam.normalize_depth:
            d = (d - cam.min_depth) / (cam.max_depth - cam.min_depth)
        return d.astype(np.float32)

    def _shade(self, planar: np.ndarray, slot: np.ndarray) -> np.ndarray:
        """One palette lookup per pixel: colour of the slot at the quantised distance."""
        level = np.minimum(planar, SHADE_FAR_M) * ((SHADE_LEVELS - 1) / SHADE_FAR_M)
        return np.take(self.palette, slot * SHADE_LEVELS + level.astype(np.int32), axis=0)
