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

SHADE_LEVELS = 32  # distance shading is quantised so RGB is one palette lookup per pixel
SHADE_FAR_M = 8.0  # distance at which shading reaches its darkest level
SHADE_MIN = 0.35  # brightness kept at SHADE_FAR_M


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
    """Renders rgb/depth/semantic for a camera pose in one scene; per-scene work is done once."""

    def __init__(self, geometry: Geometry, camera: CameraConfig | None = None):
        self.geometry = geometry
        self.camera = cam = camera or CameraConfig()
        tan_h = np.tan(np.radians(cam.hfov_deg) / 2)
        tan_v = tan_h * cam.height / cam.width  # square pixels
        self.u = (tan_h * ((np.arange(cam.width) + 0.5) * 2 / cam.width - 1)).astype(np.float64)
        self.v = (tan_v * (1 - (np.arange(cam.height) + 0.5) * 2 / cam.height)).astype(np.float32)
        self.tan_h = tan_h
        self._prepare_segments()
        self._prepare_background()
        self._prepare_palette()

    def _prepare_segments(self) -> None:
        g, h = self.geometry, self.camera.camera_height
        self.ax, self.az = g.segments[:, 0].copy(), g.segments[:, 1].copy()
        self.ex, self.ez = g.segments[:, 2] - self.ax, g.segments[:, 3] - self.az
        self.seg_ids = g.instance_ids
        # Band edges relative to the camera: a ray of slope v at depth t is at height h + v t.
        self.rel_lo = (g.bands[:, 0] - h).astype(np.float32)
        self.rel_hi = (g.bands[:, 1] - h).astype(np.float32)

    def _prepare_background(self) -> None:
        """Floor and ceiling depend on the row only: planar depth h / |v| (or (c - h) / v)."""
        g, h = self.geometry, self.camera.camera_height
        up = self.v > 0
        ceiling = np.inf if g.ceiling_height is None else g.ceiling_height - h
        self.bg_depth = np.where(up, ceiling / self.v, h / -self.v)
        self.bg_depth = self.bg_depth.astype(np.float32)[:, None]
        n = len(g.colours)  # palette slots: instance ids, then floor (n), ceiling (n + 1)
        self.bg_ids = np.where(up, n + 1, n).astype(np.int32)[:, None]

    def _prepare_palette(self) -> None:
        levels = np.arange(SHADE_LEVELS) / (SHADE_LEVELS - 1)
        shade = 1.0 - (1.0 - SHADE_MIN) * levels
        g = self.geometry
        colours = np.vstack([g.colours, [g.floor_colour, g.ceiling_colour]]).astype(np.float64)
        self.palette = (colours[:, None, :] * shade[None, :, None]).round().astype(np.uint8)
        self.palette = self.palette.reshape(-1, 3)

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
        """K nearest hits per column, sorted: depth [W, K] and segment index [W, K] (-1 = none)."""
        k = min(self.camera.max_layers, t.shape[1])
        if k == 0:
            return np.full((len(self.u), 0), np.inf), np.zeros((len(self.u), 0), np.int64)
        part = np.argpartition(t, k - 1, axis=1)[:, :k] if k < t.shape[1] else None
        cols = np.arange(t.shape[0])[:, None]
        order = part if part is not None else np.broadcast_to(np.arange(k), t.shape)
        tk = t[cols, order]
        srt = np.argsort(tk, axis=1)
        tk, order = tk[cols, srt], order[cols, srt]
        used = int(np.isfinite(tk).any(axis=0).sum())  # trim layers no column uses
        return tk[:, :used], idx[order[:, :used]]

    def render(self, x: float, z: float, yaw: float) -> dict[str, np.ndarray]:
        """Observations at camera position (x, z) and yaw: Habitat keys, dtypes and shapes."""
        planar, slot = self._compose(*self._layers(*self._hits(x, z, yaw)))
        semantic = np.where(slot >= len(self.geometry.colours), 0, slot)
        return {
            "rgb": self._shade(planar, slot),
            "depth": self._depth(planar)[..., None],
            "semantic": semantic[..., None],
        }

    def _compose(self, tk: np.ndarray, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel, the first layer whose band the row's ray crosses; floor/ceiling otherwise."""
        W, K = tk.shape
        if K == 0:
            return np.broadcast_to(self.bg_depth, (len(self.v), W)).copy(), np.broadcast_to(
                self.bg_ids, (len(self.v), W)
            ).copy()
        tk32 = tk.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            v_lo = self.rel_lo[seg] / tk32  # a row sees layer k iff v_lo <= v <= v_hi
            v_hi = self.rel_hi[seg] / tk32
        v = self.v[:, None, None]
        covered = (v >= v_lo) & (v <= v_hi)  # [H, W, K]; inf depth gives 0/inf bounds -> False
        first = covered.argmax(axis=2)
        hit = np.take_along_axis(covered, first[..., None], axis=2)[..., 0]
        flat = np.arange(W)[None, :] * K + first
        planar = tk32.reshape(-1)[flat]
        ids = self.seg_ids[seg].reshape(-1)
        inst = ids[flat]
        planar = self._top_faces(planar, flat, tk32, seg, ids)
        planar = np.where(hit, planar, self.bg_depth)
        inst = np.where(hit, inst, self.bg_ids)
        return planar, inst

    def _top_faces(self, planar, flat, tk32, seg, ids) -> np.ndarray:
        """A pixel whose first covering hit leaves a footprint it entered above (or below) the
        band sees the horizontal face: its depth is where the ray crosses that band edge."""
        W, K = tk32.shape
        ids_k = ids.reshape(W, K)
        earlier = np.tril(np.ones((K, K), bool), -1)  # earlier[k, j]: hit j comes before hit k
        same = (ids_k[:, :, None] == ids_k[:, None, :]) & earlier & np.isfinite(tk32)[:, None, :]
        entered = np.where(same, tk32[:, None, :], -np.inf).max(axis=2).reshape(-1)  # [W*K]
        t_in = entered[flat.reshape(-1)]
        face = np.flatnonzero(np.isfinite(t_in))
        if face.size == 0:
            return planar
        v = self.v[face // W]
        s = seg.reshape(-1)[flat.reshape(-1)[face]]
        t_face = np.where(v < 0, self.rel_hi[s], self.rel_lo[s]) / v
        out = planar.reshape(-1).copy()
        good = (t_face >= t_in[face]) & (t_face <= out[face])
        out[face[good]] = t_face[good]
        return out.reshape(planar.shape)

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
