"""The scene data model shared by the world (geometry, geodesics, episodes) and the renderer.

A scene is a small data file (one compressed ``.npz``: grids and segment arrays plus a JSON
header), never code. Conventions are Habitat's: y up, forward is -z, a yaw ``theta`` about +y
gives the heading ``(-sin theta, 0, -cos theta)``; positions are ``[x, y, z]`` with the floor at
y = 0.

Grids are indexed ``[row, col]`` = ``[z, x]``. ``origin_xz`` is the world (x, z) of the *corner*
of cell (0, 0); cell (r, c) covers x in [ox + c*cell, ox + (c+1)*cell), z likewise with r, and its
centre is at ``ox + (c + 0.5) * cell``.

- ``occupancy``: True where walls or furniture block the agent's height band [0, 0.88 m].
- ``navigable``: free cells whose Euclidean distance to the nearest blocked cell is above the
  eroded radius (0.20 m = ceil(0.18 / 0.05) cells, as Habitat's navmesh erosion).
- ``clearance``: distance (m) from each cell centre to the nearest blocked cell (the expert's
  clearance term and the erosion both read it).
- ``islands``: int32 connected-component label of ``navigable`` (0 = not navigable).
- ``segments`` [S, 4] (x0, z0, x1, z1), ``seg_y`` [S, 2] (bottom, top), ``seg_instance`` [S]:
  the vertical faces of walls and furniture for a 2.5D raycaster.
- ``instances``: ids start at 1 (0 means "no geometry" in a semantic image); ``instances[i].id``
  is ``i + 1``.

Motion (Habitat ObjectNav actions, ``allow_sliding=False``) lives here too because the env
calls it every step: ``move_forward`` samples the 0.25 m segment every 2.5 cm and stops at the
last navigable sample; ``turn`` adds +-30 degrees of yaw.
"""

from __future__ import annotations

import json
import math
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from edgenav.errors import EdgeNavError
from orin_emu.atomic import atomic_path

CELL_M = 0.05
AGENT_RADIUS_M = 0.18
ERODED_RADIUS_M = math.ceil(AGENT_RADIUS_M / CELL_M) * CELL_M  # Habitat: ceil(radius/cell) cells
AGENT_HEIGHT_M = 0.88
CAMERA_HEIGHT_M = 0.88
FORWARD_STEP_M = 0.25
FORWARD_SAMPLE_M = 0.025  # <= 2.5 cm samples along a forward step
TURN_RAD = math.radians(30.0)

# Actions (Habitat ObjectNav four-action set).
STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
ACTIONS = ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")

# HM3D's six ObjectNav goal categories and their ids.
GOAL_CATEGORIES = ("chair", "bed", "plant", "toilet", "tv_monitor", "sofa")
CATEGORY_ID = {name: i for i, name in enumerate(GOAL_CATEGORIES)}

SCENE_FORMAT_VERSION = 1


@dataclass
class Instance:
    """One object (or wall piece): what the semantic sensor reports and goals refer to."""

    id: int
    category: str
    goal_category: int | None
    bbox_xz: tuple[float, float, float, float]  # x0, z0, x1, z1
    y_range: tuple[float, float]
    room: str
    color: tuple[int, int, int]

    @property
    def center(self) -> np.ndarray:
        """[x, y, z] of the bounding-box centre (Habitat goal ``position``)."""
        x0, z0, x1, z1 = self.bbox_xz
        return np.array([(x0 + x1) / 2, (self.y_range[0] + self.y_range[1]) / 2, (z0 + z1) / 2])


@dataclass
class Room:
    name: str
    type: str
    bbox_xz: tuple[float, float, float, float]
    # Axis-aligned (x0, z0, x1, z1) rectangles whose union is the room (rooms are grown on a
    # coarse grid, so they can be L-shaped).
    rects: list[tuple[float, float, float, float]] = field(default_factory=list)


@dataclass
class Scene:
    scene_id: str
    family: str
    origin_xz: tuple[float, float]
    occupancy: np.ndarray  # bool [rows, cols]
    segments: np.ndarray  # float32 [S, 4]
    seg_instance: np.ndarray  # int32 [S]
    seg_y: np.ndarray  # float32 [S, 2]
    instances: list[Instance]
    rooms: list[Room]
    floor_y: float = 0.0
    ceiling_y: float = 2.5
    cell_m: float = CELL_M
    seed: int | None = None
    # Derived from occupancy (computed in __post_init__, not stored).
    clearance: np.ndarray = field(init=False, repr=False)
    navigable: np.ndarray = field(init=False, repr=False)
    islands: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.occupancy = np.asarray(self.occupancy, dtype=bool)
        self.segments = np.asarray(self.segments, dtype=np.float32).reshape(-1, 4)
        self.seg_instance = np.asarray(self.seg_instance, dtype=np.int32).reshape(-1)
        self.seg_y = np.asarray(self.seg_y, dtype=np.float32).reshape(-1, 2)
        self.clearance, self.navigable = navigable_from_occupancy(self.occupancy, self.cell_m)
        self.islands, _ = ndimage.label(self.navigable, structure=np.ones((3, 3), bool))
        self.islands = self.islands.astype(np.int32)

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupancy.shape

    def world_to_cell(self, x: float, z: float) -> tuple[int, int]:
        """(row, col) of the cell containing world (x, z); may lie outside the grid."""
        return (
            int(math.floor((z - self.origin_xz[1]) / self.cell_m)),
            int(math.floor((x - self.origin_xz[0]) / self.cell_m)),
        )

    def cell_to_world(self, row, col) -> tuple:
        """World (x, z) of cell centres; works on scalars and arrays."""
        return (
            self.origin_xz[0] + (np.asarray(col) + 0.5) * self.cell_m,
            self.origin_xz[1] + (np.asarray(row) + 0.5) * self.cell_m,
        )

    def cell_slice(self, bbox_xz) -> tuple[slice, slice]:
        """(rows, cols) slices of every cell overlapping the open box (x0, z0, x1, z1)."""
        return box_slice(bbox_xz, self.origin_xz, self.cell_m, self.shape)

    def is_navigable(self, x: float, z: float) -> bool:
        r, c = self.world_to_cell(x, z)
        rows, cols = self.navigable.shape
        return 0 <= r < rows and 0 <= c < cols and bool(self.navigable[r, c])

    def edge_clearance(self, x: float, z: float) -> float:
        """Distance (m) from a point to the navigable area's edge: habitat-sim's
        ``distance_to_closest_obstacle`` on the eroded navmesh (the expert's clearance term)."""
        r, c = self.world_to_cell(x, z)
        return float(self.clearance[r, c]) - ERODED_RADIUS_M

    def instance(self, instance_id: int) -> Instance:
        return self.instances[instance_id - 1]

    def goal_instances(self, category: int) -> list[Instance]:
        return [i for i in self.instances if i.goal_category == category]

    def semantic_categories(self) -> np.ndarray:
        """int64 table instance id -> goal category id (-1 for non-goal and for id 0)."""
        table = np.full(len(self.instances) + 1, -1, dtype=np.int64)
        for inst in self.instances:
            if inst.goal_category is not None:
                table[inst.id] = inst.goal_category
        return table

    # ---- storage ---------------------------------------------------------------------------
    def header(self) -> dict:
        return {
            "format": SCENE_FORMAT_VERSION,
            "scene_id": self.scene_id,
            "family": self.family,
            "origin_xz": list(self.origin_xz),
            "floor_y": self.floor_y,
            "ceiling_y": self.ceiling_y,
            "cell_m": self.cell_m,
            "seed": self.seed,
            "instances": [asdict(i) for i in self.instances],
            "rooms": [asdict(r) for r in self.rooms],
        }

    def save(self, path: str | Path) -> Path:
        """Write one compressed .npz atomically (temp file + os.replace)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path, suffix=".tmp.npz") as tmp:  # numpy appends .npz if missing
            np.savez_compressed(
                tmp,
                header=np.array(json.dumps(self.header())),
                occupancy=np.packbits(self.occupancy, axis=None),
                shape=np.array(self.occupancy.shape, dtype=np.int64),
                segments=self.segments,
                seg_instance=self.seg_instance,
                seg_y=self.seg_y,
            )
        return path

    @classmethod
    def load(cls, path: str | Path) -> Scene:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                head = json.loads(str(data["header"]))
                shape = tuple(int(s) for s in data["shape"])
                occ = np.unpackbits(data["occupancy"])[: shape[0] * shape[1]].reshape(shape)
                arrays = {k: data[k] for k in ("segments", "seg_instance", "seg_y")}
            if head.get("format") != SCENE_FORMAT_VERSION:
                raise ValueError(f"unsupported scene format {head.get('format')!r}")
            instances = [
                Instance(
                    **{
                        **i,
                        "bbox_xz": tuple(i["bbox_xz"]),
                        "y_range": tuple(i["y_range"]),
                        "color": tuple(i["color"]),
                    }
                )
                for i in head["instances"]
            ]
            rooms = [
                Room(r["name"], r["type"], tuple(r["bbox_xz"]), [tuple(c) for c in r["rects"]])
                for r in head["rooms"]
            ]
            return cls(
                scene_id=head["scene_id"],
                family=head["family"],
                origin_xz=tuple(head["origin_xz"]),
                occupancy=occ.astype(bool),
                instances=instances,
                rooms=rooms,
                floor_y=head["floor_y"],
                ceiling_y=head["ceiling_y"],
                cell_m=head["cell_m"],
                seed=head.get("seed"),
                **arrays,
            )
        except FileNotFoundError:
            raise EdgeNavError(f"{path}: scene file not found") from None
        except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile, EOFError) as e:
            raise EdgeNavError(f"{path}: corrupt scene file ({type(e).__name__}: {e})") from None


def navigable_from_occupancy(occupancy: np.ndarray, cell_m: float = CELL_M):
    """(clearance in metres, navigable mask): EDT of free space > the eroded radius.

    The grid border counts as blocked, so nothing outside the map is ever navigable.
    """
    free = np.pad(~occupancy, 1, constant_values=False)
    clearance = ndimage.distance_transform_edt(free)[1:-1, 1:-1] * cell_m
    # EDT measures centre to blocked-cell centre; the wall face is half a cell nearer.
    clearance = np.maximum(clearance - cell_m / 2, 0.0).astype(np.float32)
    return clearance, clearance > ERODED_RADIUS_M


def box_slice(bbox_xz, origin_xz, cell_m: float, shape) -> tuple[slice, slice]:
    """Grid slices of the cells a box overlaps (a hair of tolerance against float noise)."""
    x0, z0, x1, z1 = bbox_xz
    ox, oz = origin_xz
    r0 = max(0, math.floor((z0 - oz) / cell_m + 1e-6))
    r1 = min(shape[0], math.ceil((z1 - oz) / cell_m - 1e-6))
    c0 = max(0, math.floor((x0 - ox) / cell_m + 1e-6))
    c1 = min(shape[1], math.ceil((x1 - ox) / cell_m - 1e-6))
    return slice(r0, max(r0, r1)), slice(c0, max(c0, c1))


def heading(yaw: float) -> tuple[float, float]:
    """(dx, dz) unit heading of a yaw about +y (forward is -z)."""
    return -math.sin(yaw), -math.cos(yaw)


def wrap_angle(a: float) -> float:
    """Angle in (-pi, pi]."""
    a = math.fmod(a + math.pi, 2 * math.pi)
    if a <= 0:
        a += 2 * math.pi
    return a - math.pi


def yaw_to_quaternion(yaw: float) -> list[float]:
    """[x, y, z, w] of a rotation by ``yaw`` about +y (habitat's start_rotation layout)."""
    return [0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)]


def quaternion_to_yaw(q) -> float:
    x, y, z, w = (float(v) for v in q)
    return wrap_angle(2.0 * math.atan2(y, w))


def turn(yaw: float, action: int) -> float:
    """New yaw after TURN_LEFT (+30 deg) or TURN_RIGHT (-30 deg); other actions keep it."""
    if action == TURN_LEFT:
        return wrap_angle(yaw + TURN_RAD)
    if action == TURN_RIGHT:
        return wrap_angle(yaw - TURN_RAD)
    return yaw


def move_forward(
    scene: Scene, x: float, z: float, yaw: float, step_m: float = FORWARD_STEP_M
) -> tuple[float, float, bool]:
    """Habitat MOVE_FORWARD without sliding: (x, z, collided).

    The segment is sampled every 2.5 cm; the agent stops at the last navigable sample before
    the first blocked one and ``collided`` is set. A few grid lookups, no allocation per step.
    """
    dx, dz = heading(yaw)
    nav = scene.navigable
    rows, cols = nav.shape
    ox, oz = scene.origin_xz
    inv = 1.0 / scene.cell_m
    n = max(1, math.ceil(step_m / FORWARD_SAMPLE_M - 1e-9))
    ds = step_m / n
    nx, nz = x, z
    for k in range(1, n + 1):
        sx, sz = x + dx * ds * k, z + dz * ds * k
        r, c = int((sz - oz) * inv // 1), int((sx - ox) * inv // 1)
        if not (0 <= r < rows and 0 <= c < cols and nav[r, c]):
            return nx, nz, True
        nx, nz = sx, sz
    return nx, nz, False
