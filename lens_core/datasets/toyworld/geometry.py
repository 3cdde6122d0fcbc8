"""Exact geometry of a toy world: yawed boxes, an optional ground plane, ray casting and density.

A box is given by its centre, its half sizes along its own axes and a yaw (rotation about
the world z axis). The world frame has z up. A box is either solid inside (a block) or
solid outside (the room shell of the indoor preset: walls, floor and ceiling bound the
free space). Ray casting is analytic (slab test in each box's frame, ray-plane for the
ground) and vectorised over rays; the loop runs over the boxes (a few dozen).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Hits closer than this along a ray are ignored (the ray leaves the surface it starts on).
RAY_EPSILON = 1e-6


@dataclass(frozen=True, eq=False)
class Boxes:
    """B boxes that can each turn about the world z axis."""

    centres: np.ndarray
    """(B, 3) box centres in world coordinates, metres."""
    half_sizes: np.ndarray
    """(B, 3) half extents along the box's own x, y, z axes, metres."""
    yaws: np.ndarray
    """(B,) rotation of each box about the world z axis, radians."""
    solid_inside: np.ndarray
    """(B,) True for a block (matter inside), False for a shell (matter outside, free space inside)."""
    names: tuple[str, ...]
    """(B,) what each box stands for, e.g. "building", "table", "room"."""

    def __post_init__(self) -> None:
        n = len(self.names)
        for name, shape in (("centres", (n, 3)), ("half_sizes", (n, 3)), ("yaws", (n,)), ("solid_inside", (n,))):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"boxes.{name}: expected shape {shape}, got {np.shape(getattr(self, name))}")
        if np.any(np.asarray(self.half_sizes) <= 0):
            raise ValueError("boxes.half_sizes: every half size must be positive")

    def __len__(self) -> int:
        return len(self.names)

    def to_local(self, index: np.ndarray | int, vectors: np.ndarray, points: bool = True) -> np.ndarray:
        """(N, 3) world points (or directions when points=False) in the frame of box `index` (scalar or (N,))."""
        yaw = self.yaws[index]
        cos, sin = np.cos(yaw), np.sin(yaw)
        rel = vectors - self.centres[index] if points else vectors
        x = cos * rel[..., 0] + sin * rel[..., 1]  # R_z(-yaw) @ rel
        y = -sin * rel[..., 0] + cos * rel[..., 1]
        return np.stack([x, y, rel[..., 2]], axis=-1)

    def to_world_directions(self, index: np.ndarray | int, vectors: np.ndarray) -> np.ndarray:
        """(N, 3) directions from the frame of box `index` to world axes."""
        yaw = self.yaws[index]
        cos, sin = np.cos(yaw), np.sin(yaw)
        x = cos * vectors[..., 0] - sin * vectors[..., 1]  # R_z(yaw) @ v
        y = sin * vectors[..., 0] + cos * vectors[..., 1]
        return np.stack([x, y, vectors[..., 2]], axis=-1)

    def corners(self) -> np.ndarray:
        """(B, 8, 3) world coordinates of every box corner."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        local = signs[None] * self.half_sizes[:, None]  # (B, 8, 3)
        out = np.stack([self.to_world_directions(b, local[b]) for b in range(len(self))]) if len(self) else local
        return out + self.centres[:, None]


@dataclass(frozen=True, eq=False)
class Geometry:
    """Everything solid in a toy world."""

    boxes: Boxes
    """Blocks and, indoors, the room shell."""
    ground: bool
    """True when the plane z = 0 is the ground (matter below it, an infinite floor)."""


@dataclass(frozen=True, eq=False)
class RayHits:
    """Where N rays first meet a surface. Rays that meet nothing have t = inf and box = -1."""

    t: np.ndarray
    """(N,) distance along the unit ray to the hit, metres (inf for a miss)."""
    box: np.ndarray
    """(N,) index of the box hit, -1 for the ground or a miss."""
    ground: np.ndarray
    """(N,) True where the ray hit the ground plane."""
    face: np.ndarray
    """(N,) face of the box hit: 2 * axis + (1 on the + side), axis 0 x, 1 y, 2 z; -1 for no box."""
    normal: np.ndarray
    """(N, 3) unit world normal at the hit, facing the ray (zero for a miss)."""
    uv: np.ndarray
    """(N, 2) surface coordinates in metres: along the face from its corner, or world (x, y) on the ground."""

    @property
    def hit(self) -> np.ndarray:
        """(N,) True where the ray met a surface."""
        return np.isfinite(self.t)


def ray_box_distance(origins: np.ndarray, directions: np.ndarray, boxes: Boxes, index: int) -> np.ndarray:
    """(N,) distance to box `index` along each unit ray (slab test), inf where the ray misses.

    A ray starting inside the box meets its far side (t_exit); this is how a shell is seen from within.
    """
    o = boxes.to_local(index, origins)  # (N, 3) or (1, 3)
    d = boxes.to_local(index, directions, points=False)  # (N, 3)
    half = boxes.half_sizes[index]
    t_enter, t_exit = -np.inf, np.inf
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in range(3):  # one slab per axis; fmin / fmax drop the NaN of 0 * inf
            inv = 1.0 / d[:, axis]
            t_low = (-half[axis] - o[:, axis]) * inv
            t_high = (half[axis] - o[:, axis]) * inv
            t_enter = np.fmax(t_enter, np.fmin(t_low, t_high))
            t_exit = np.fmin(t_exit, np.fmax(t_low, t_high))
    t = np.where(t_enter > RAY_EPSILON, t_enter, t_exit)
    return np.where((t_exit >= t_enter) & (t > RAY_EPSILON), t, np.inf)


def ground_distance(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(N,) distance to the plane z = 0 along each unit ray, inf where the ray never reaches it."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -origins[..., 2] / directions[..., 2]
    return np.where(np.isfinite(t) & (t > RAY_EPSILON), t, np.inf)


def cast_rays(geometry: Geometry, origins: np.ndarray, directions: np.ndarray) -> RayHits:
    """First surface along each ray: origins (N, 3) or (1, 3), unit directions (N, 3)."""
    origins = np.asarray(origins, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    n = directions.shape[0]
    t_best = ground_distance(origins, directions) if geometry.ground else np.full(n, np.inf)
    box_best = np.full(n, -1, dtype=np.int64)
    for b in range(len(geometry.boxes)):
        t = ray_box_distance(origins, directions, geometry.boxes, b)
        closer = t < t_best
        t_best = np.where(closer, t, t_best)
        box_best[closer] = b
    return _describe_hits(geometry, origins, directions, t_best, box_best)


def _describe_hits(
    geometry: Geometry, origins: np.ndarray, directions: np.ndarray, t: np.ndarray, box: np.ndarray
) -> RayHits:
    """Face, normal and surface coordinates at each hit."""
    n = t.shape[0]
    hit = np.isfinite(t)
    points = origins + np.where(hit, t, 0.0)[:, None] * directions  # (N, 3)
    face = np.full(n, -1, dtype=np.int64)
    normal = np.zeros((n, 3))
    uv = np.zeros((n, 2))
    ground = hit & (box < 0)
    normal[ground] = (0.0, 0.0, 1.0)
    uv[ground] = points[ground, :2]
    on_box = box >= 0
    if np.any(on_box):
        idx = box[on_box]
        boxes = geometry.boxes
        half = boxes.half_sizes[idx]  # (M, 3)
        local = boxes.to_local(idx, points[on_box])  # (M, 3)
        scaled = local / half
        axis = np.argmax(np.abs(scaled), axis=-1)  # (M,) the face the point lies on
        rows = np.arange(idx.shape[0])
        positive = scaled[rows, axis] > 0
        face[on_box] = 2 * axis + positive
        local_normal = np.zeros_like(local)
        local_normal[rows, axis] = np.where(positive, 1.0, -1.0)
        normal[on_box] = boxes.to_world_directions(idx, local_normal)
        corner = local + half  # measured from the box's low corner
        # The two in-face coordinates: x faces (y, z), y faces (x, z), z faces (x, y).
        first = np.where(axis == 0, corner[:, 1], corner[:, 0])
        second = np.where(axis == 2, corner[:, 1], corner[:, 2])
        uv[on_box] = np.stack([first, second], axis=-1)
    facing_away = np.sum(normal * directions, axis=-1) > 0
    normal[facing_away] *= -1.0
    return RayHits(t=t, box=np.where(hit, box, -1), ground=ground, face=face, normal=normal, uv=uv)


def box_signed_distance(points: np.ndarray, boxes: Boxes, index: int) -> np.ndarray:
    """(N,) exact signed distance from points to the surface of box `index`: negative inside the box."""
    q = np.abs(boxes.to_local(index, points)) - boxes.half_sizes[index]  # (N, 3)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    return outside + inside


def signed_distance(geometry: Geometry, points: np.ndarray) -> np.ndarray:
    """(N,) signed distance to the nearest matter: positive in free space, negative inside matter.

    The minimum over the solids' exact distances: exact in free space, a bound inside matter.
    """
    points = np.asarray(points, dtype=np.float64)
    best = points[:, 2].copy() if geometry.ground else np.full(points.shape[0], np.inf)
    for b in range(len(geometry.boxes)):
        d = box_signed_distance(points, geometry.boxes, b)
        best = np.minimum(best, d if geometry.boxes.solid_inside[b] else -d)
    return best


def occupied(geometry: Geometry, points: np.ndarray) -> np.ndarray:
    """(N,) True where a point lies in matter: inside a block, below the ground or beyond a shell."""
    points = np.asarray(points, dtype=np.float64)
    inside = points[:, 2] < 0.0 if geometry.ground else np.zeros(points.shape[0], dtype=bool)
    for b in range(len(geometry.boxes)):
        within = np.all(np.abs(geometry.boxes.to_local(b, points)) < geometry.boxes.half_sizes[b], axis=-1)
        inside |= within if geometry.boxes.solid_inside[b] else ~within
    return inside


def inside_any_block(geometry: Geometry, points: np.ndarray) -> np.ndarray:
    """(N,) True where a point lies strictly inside a block (shells and ground not counted)."""
    points = np.asarray(points, dtype=np.float64)
    inside = np.zeros(points.shape[0], dtype=bool)
    for b in np.flatnonzero(geometry.boxes.solid_inside):
        inside |= np.all(np.abs(geometry.boxes.to_local(b, points)) < geometry.boxes.half_sizes[b], axis=-1)
    return inside
