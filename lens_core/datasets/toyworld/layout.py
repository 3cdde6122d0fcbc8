"""Procedural layouts of the two presets: where the blocks stand and what they look like.

outdoor: a paved square of size `area` centred on the origin, ringed by buildings of
random width, depth, height and slight yaw, with street gaps between some of them; four
distant towers as landmarks; props (kiosks, statues, benches, ...) on the square, kept
`clearance` away from both camera paths. Ground plane z = 0, sky above.

indoor: a room (walls, floor and ceiling as one shell) of floor size `area` and height
`room_height` centred on the origin, a table with objects and chairs in the middle and
furniture along the walls, kept `clearance` away from both camera paths.

Both presets add `clutter` blocks just outside the training loop, `clutter_gap` from it
(pillars and counters indoors; pillars and two building facades outdoors), so that the band
within d_max of the training cameras, where LENS puts its virtual cameras, cuts into matter.
They are drawn from their own random stream after everything else, so the rest of a seed's
layout does not depend on them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lens_core.datasets.toyworld.config import ToyWorldConfig
from lens_core.datasets.toyworld.geometry import Boxes, Geometry
from lens_core.datasets.toyworld.textures import Materials, Pattern, hash_unit, hsv_to_rgb
from lens_core.datasets.toyworld.trajectories import CameraPaths

_GOLDEN = 0.6180339887498949
_ROOM_FACES = ("wall -x", "wall +x", "wall -y", "wall +y", "floor", "ceiling")


@dataclass(frozen=True, eq=False)
class Layout:
    """Geometry, materials and lighting of one toy world."""

    geometry: Geometry
    """Solid boxes (and the ground plane outdoors)."""
    materials: Materials
    """Texture parameters per surface id."""
    face_surface: np.ndarray
    """(B, 6) surface id of each face of each box (a block's faces share one id; a room's do not)."""
    ground_surface: int
    """Surface id of the ground plane, -1 without one."""
    surface_names: tuple[str, ...]
    """(S,) what each surface is, e.g. "ground", "building 3", "wall +x"."""
    light: np.ndarray
    """(3,) unit direction towards the sun / main light."""
    ambient: float
    """Light factor of a face turned away from the light."""
    diffuse: float
    """Extra light factor of a face turned to the light: factor = ambient + diffuse (1 + n.l) / 2."""
    fog_distance: float
    """Aerial perspective: colours fade to the horizon colour as 1 - exp(-t / fog_distance); inf disables."""
    sky_key: int
    """Hash key of the cloud pattern."""


@dataclass
class _Builder:
    """Collects blocks and their materials while a layout is generated (local to one call)."""

    rng: np.random.Generator
    seed: int
    hue: float = 0.0
    centres: list = field(default_factory=list)
    half_sizes: list = field(default_factory=list)
    yaws: list = field(default_factory=list)
    solid: list = field(default_factory=list)
    box_names: list = field(default_factory=list)
    faces: list = field(default_factory=list)
    surfaces: list = field(default_factory=list)  # (name, pattern, base, accent, cell, region)

    def next_hue(self) -> float:
        """Hues along the golden-ratio sequence: every block gets a hue far from the others'."""
        self.hue = (self.hue + _GOLDEN) % 1.0
        return self.hue

    def colour(self, saturation: tuple[float, float], value: tuple[float, float]) -> np.ndarray:
        return hsv_to_rgb(self.next_hue(), self.rng.uniform(*saturation), self.rng.uniform(*value))

    def add_surface(self, name, pattern, base, accent, cell, region=(0.0, 0.0)) -> int:
        self.surfaces.append((name, int(pattern), np.asarray(base), np.asarray(accent), cell, region))
        return len(self.surfaces) - 1

    def add_box(self, name, centre, half, yaw, face_surfaces, solid=True) -> None:
        self.centres.append(np.asarray(centre, dtype=np.float64))
        self.half_sizes.append(np.asarray(half, dtype=np.float64))
        self.yaws.append(float(yaw))
        self.solid.append(solid)
        self.box_names.append(name)
        self.faces.append(face_surfaces)

    def add_block(self, name, xy, size, yaw, pattern, base, accent, cell, z0=0.0) -> None:
        """A block standing on z0 with footprint centre xy and size (width x, depth y, height z)."""
        half = np.asarray(size, dtype=np.float64) / 2
        surface = self.add_surface(f"{name} {len(self.box_names)}", pattern, base, accent, cell)
        self.add_box(name, (xy[0], xy[1], z0 + half[2]), half, yaw, [surface] * 6)

    def footprint_distance(self, points: np.ndarray, xy, size, yaw) -> float:
        """Least distance from (P, 2) points to a yawed rectangle (0 inside)."""
        cos, sin = np.cos(yaw), np.sin(yaw)
        rel = points - np.asarray(xy)
        local = np.stack([cos * rel[:, 0] + sin * rel[:, 1], -sin * rel[:, 0] + cos * rel[:, 1]], axis=-1)
        q = np.abs(local) - np.asarray(size[:2]) / 2
        return float(np.min(np.linalg.norm(np.maximum(q, 0.0), axis=-1)))

    def finish(self, ground_surface: int, light, ambient, diffuse, fog_distance) -> Layout:
        boxes = Boxes(
            centres=np.array(self.centres).reshape(-1, 3),
            half_sizes=np.array(self.half_sizes).reshape(-1, 3),
            yaws=np.array(self.yaws, dtype=np.float64),
            solid_inside=np.array(self.solid, dtype=bool),
            names=tuple(self.box_names),
        )
        names, patterns, bases, accents, cells, regions = zip(*self.surfaces, strict=True)
        materials = Materials(
            pattern=np.array(patterns, dtype=np.int64),
            base=np.clip(np.array(bases, dtype=np.float64), 0.0, 1.0),
            accent=np.clip(np.array(accents, dtype=np.float64), 0.0, 1.0),
            cell=np.array(cells, dtype=np.float64),
            key=(hash_unit(self.seed, np.arange(len(names))) * 4294967296.0).astype(np.uint32),
            region=np.array(regions, dtype=np.float64),
        )
        light = np.asarray(light, dtype=np.float64)
        return Layout(
            geometry=Geometry(boxes=boxes, ground=ground_surface >= 0),
            materials=materials,
            face_surface=np.array(self.faces, dtype=np.int64).reshape(-1, 6),
            ground_surface=ground_surface,
            surface_names=tuple(names),
            light=light / np.linalg.norm(light),
            ambient=ambient,
            diffuse=diffuse,
            fog_distance=fog_distance,
            sky_key=int(hash_unit(self.seed, 77) * 4294967296.0),
        )


def build_layout(config: ToyWorldConfig, paths: CameraPaths) -> Layout:
    """The blocks, materials and lights of a preset; depends on the seed, not on the frame counts."""
    builder = _Builder(rng=np.random.default_rng([config.seed, 1]), seed=config.seed)
    builder.hue = builder.rng.uniform()
    path_points = np.concatenate([paths.train.polyline(), paths.test.polyline()])  # (P, 2)
    build = _outdoor if config.preset == "outdoor" else _indoor
    return build(builder, config, path_points, lambda: _place_clutter(builder, config, paths, path_points))


def _outdoor(b: _Builder, config: ToyWorldConfig, path_points: np.ndarray, add_clutter) -> Layout:
    rng = b.rng
    hx, hy = config.area[0] / 2, config.area[1] / 2
    ground = b.add_surface(
        "ground", Pattern.PAVING, (0.62, 0.58, 0.52), (0.45, 0.5, 0.62), (0.9, 0.9), region=(hx + 0.5, hy + 0.5)
    )
    # Rows of buildings facing the square; the rows along x run past the corners to close them.
    for along_x, sign in ((True, 1.0), (True, -1.0), (False, 1.0), (False, -1.0)):
        half_run, edge = (hx + 6.0, hy) if along_x else (hy, hx)
        a = -half_run
        while a < half_run:
            width, depth, height = rng.uniform(6, 13), rng.uniform(7, 14), rng.uniform(6, 22)
            setback, yaw = rng.uniform(0.3, 2.5), np.radians(rng.uniform(-7, 7))
            perp = sign * (edge + setback + depth / 2)
            along = a + width / 2
            xy, size = ((along, perp), (width, depth, height)) if along_x else ((perp, along), (depth, width, height))
            _add_building(b, xy, size, yaw)
            r = rng.uniform()
            a += width + (0.0 if r < 0.45 else rng.uniform(0.5, 2.0) if r < 0.8 else rng.uniform(4.0, 7.0))
    for k in range(4):  # distant landmarks, one per quadrant
        angle = np.radians(45 + 90 * k + rng.uniform(-25, 25))
        dist, side = rng.uniform(55, 85), rng.uniform(10, 18)
        pattern = Pattern.FACADE if rng.uniform() < 0.5 else Pattern.PANELS
        base = b.colour((0.1, 0.4), (0.55, 0.85))
        b.add_block(
            "tower", (dist * np.cos(angle), dist * np.sin(angle)), (side, side, rng.uniform(30, 60)),
            rng.uniform(0, np.pi / 2), pattern, base, b.colour((0.4, 0.6), (0.4, 0.6)), (rng.uniform(2.5, 4), 3.5),
        )
    _place_props(b, config, path_points, _OUTDOOR_PROPS, area=(hx - 2.0, hy - 2.0))
    add_clutter()
    return b.finish(ground, light=(0.5, 0.3, 0.8), ambient=0.35, diffuse=0.75, fog_distance=250.0)


def _add_building(b: _Builder, xy, size, yaw) -> None:
    rng = b.rng
    r = rng.uniform()
    base = b.colour((0.12, 0.45), (0.55, 0.88))
    if r < 0.6:
        pattern, accent, cell = Pattern.FACADE, b.colour((0.45, 0.7), (0.45, 0.7)), (rng.uniform(2.2, 3.5), 3.3)
    elif r < 0.8:
        pattern, accent, cell = Pattern.BRICKS, (0.78, 0.76, 0.72), (rng.uniform(1.0, 1.6), rng.uniform(0.5, 0.8))
    elif r < 0.9:
        pattern, accent, cell = Pattern.PANELS, b.colour((0.3, 0.6), (0.5, 0.8)), (rng.uniform(1.2, 2.5), 1.0)
    else:
        pattern, accent, cell = Pattern.BANDS, b.colour((0.3, 0.6), (0.5, 0.8)), (1.0, rng.uniform(0.8, 2.0))
    b.add_block("building", xy, size, yaw, pattern, base, accent, cell)


# Props: name, size ranges (x, y, z), pattern, cell (u, v).
_OUTDOOR_PROPS = (
    ("kiosk", ((2.0, 3.0), (2.0, 3.0), (2.4, 3.0)), Pattern.BANDS, (1.0, 0.5)),
    ("statue", ((1.4, 1.8), (1.4, 1.8), (0.9, 1.2)), Pattern.PLAIN, (1.0, 1.0)),
    ("planter", ((1.2, 2.0), (1.2, 2.0), (0.6, 0.8)), Pattern.BRICKS, (0.5, 0.25)),
    ("bench", ((1.8, 2.2), (0.5, 0.7), (0.45, 0.55)), Pattern.PLANKS, (2.0, 0.12)),
    ("shelter", ((2.8, 3.6), (1.2, 1.6), (2.3, 2.7)), Pattern.PANELS, (0.8, 1.0)),
    ("fountain", ((3.0, 4.5), (3.0, 4.5), (0.5, 0.7)), Pattern.BRICKS, (0.6, 0.3)),
    ("billboard", ((2.5, 3.5), (0.3, 0.4), (2.4, 3.2)), Pattern.POSTERS, (1.6, 1.4)),
    ("pillar", ((0.35, 0.5), (0.35, 0.5), (3.5, 5.0)), Pattern.PLAIN, (1.0, 1.0)),
)

_INDOOR_WALL_PROPS = (
    ("shelf", ((0.9, 1.6), (0.35, 0.45), (1.6, 2.2)), Pattern.BANDS, (1.0, 0.35)),
    ("cabinet", ((0.8, 1.4), (0.45, 0.55), (0.8, 1.0)), Pattern.PANELS, (0.45, 1.0)),
    ("sofa", ((1.6, 2.2), (0.8, 0.9), (0.75, 0.85)), Pattern.PLAIN, (1.0, 1.0)),
    ("door", ((0.9, 1.0), (0.05, 0.07), (2.0, 2.1)), Pattern.PANELS, (0.45, 1.0)),
    ("plant", ((0.4, 0.6), (0.4, 0.6), (0.9, 1.4)), Pattern.BRICKS, (0.25, 0.15)),
    ("wardrobe", ((1.0, 1.4), (0.55, 0.6), (1.9, 2.2)), Pattern.PANELS, (0.5, 1.0)),
    ("desk", ((1.1, 1.4), (0.55, 0.65), (0.72, 0.78)), Pattern.PLANKS, (1.4, 0.15)),
)


def _draw_size(rng: np.random.Generator, ranges) -> np.ndarray:
    return np.array([rng.uniform(*r) for r in ranges])


def _place_props(b: _Builder, config: ToyWorldConfig, path_points, templates, area) -> None:
    """Props anywhere on the square, `clearance` from the paths and apart from each other."""
    rng = b.rng
    order = rng.permutation(len(templates))
    placed: list[tuple[np.ndarray, float]] = []
    for i in range(config.n_props):
        name, ranges, pattern, cell = templates[order[i % len(templates)]]
        size = _draw_size(rng, ranges)
        radius = float(np.hypot(size[0], size[1]) / 2)
        for _ in range(300):
            xy = rng.uniform(-1, 1, 2) * np.asarray(area)
            yaw = rng.uniform(0, np.pi)
            apart = all(np.linalg.norm(xy - other) > radius + r + 1.0 for other, r in placed)
            if apart and b.footprint_distance(path_points, xy, size, yaw) > config.clearance:
                break
        else:
            continue  # no room for this prop; the layout stays deterministic
        placed.append((xy, radius))
        base = b.colour((0.2, 0.6), (0.5, 0.85))
        b.add_block(name, xy, size, yaw, pattern, base, b.colour((0.3, 0.7), (0.3, 0.7)), cell)
        if name == "statue":  # a column on the plinth
            column = (size[0] * 0.4, size[1] * 0.4, rng.uniform(2.0, 3.5))
            bronze = b.colour((0.3, 0.5), (0.35, 0.6))
            b.add_block("statue", xy, column, yaw, Pattern.PLAIN, bronze, base, cell, z0=size[2])


def _indoor(b: _Builder, config: ToyWorldConfig, path_points: np.ndarray, add_clutter) -> Layout:
    rng = b.rng
    hx, hy, h = config.area[0] / 2, config.area[1] / 2, config.room_height
    faces = []
    for name in _ROOM_FACES[:4]:
        base = b.colour((0.1, 0.35), (0.7, 0.92))
        accent = (0.12, 0.1, 0.09) if rng.uniform() < 0.5 else (0.92, 0.92, 0.9)
        faces.append(b.add_surface(name, Pattern.POSTERS, base, accent, (rng.uniform(1.1, 1.7), rng.uniform(0.9, 1.2))))
    wood = hsv_to_rgb(rng.uniform(0.05, 0.1), rng.uniform(0.45, 0.65), rng.uniform(0.5, 0.7))
    faces.append(b.add_surface("floor", Pattern.PLANKS, wood, wood, (rng.uniform(1.2, 2.0), rng.uniform(0.15, 0.25))))
    faces.append(b.add_surface("ceiling", Pattern.CEILING, (0.9, 0.9, 0.88), (0.9, 0.9, 0.88), (1.2, 1.2)))
    b.add_box("room", (0.0, 0.0, h / 2), (hx, hy, h / 2), 0.0, faces, solid=False)

    table_xy = rng.uniform(-1, 1, 2) * (0.3, 0.2)
    table_size = np.array([rng.uniform(1.4, 1.8), rng.uniform(0.8, 1.0), 0.75])
    table_yaw = np.radians(rng.uniform(-12, 12))
    table_wood = hsv_to_rgb(rng.uniform(0.04, 0.12), rng.uniform(0.3, 0.6), rng.uniform(0.35, 0.6))
    b.add_block("table", table_xy, table_size, table_yaw, Pattern.PLANKS, table_wood, table_wood, (0.9, 0.12))
    n_items, n_chairs = min(3, config.n_props), min(2, max(config.n_props - 3, 0))
    for _ in range(n_items):
        _add_table_item(b, table_xy, table_size, table_yaw)
    cos, sin = np.cos(table_yaw), np.sin(table_yaw)
    placed: list[tuple[np.ndarray, float]] = []
    for k in range(n_chairs):  # one at each end of the table
        offset = (1 if k == 0 else -1) * (table_size[0] / 2 + 0.35)
        xy = table_xy + offset * np.array([cos, sin])
        size = (0.45, 0.45, rng.uniform(0.85, 1.0))
        if b.footprint_distance(path_points, xy, size, table_yaw) > config.clearance:
            fabric = b.colour((0.4, 0.7), (0.4, 0.8))
            b.add_block("chair", xy, size, table_yaw, Pattern.PLAIN, fabric, (0, 0, 0), (1, 1))
            placed.append((xy, 0.32))
    for i in range(config.n_props - n_items - n_chairs):
        name, ranges, pattern, cell = _INDOOR_WALL_PROPS[i % len(_INDOOR_WALL_PROPS)]
        _add_wall_prop(b, config, path_points, placed, name, _draw_size(rng, ranges), pattern, cell, (hx, hy))
    add_clutter()
    return b.finish(-1, light=(0.35, -0.45, 0.82), ambient=0.45, diffuse=0.6, fog_distance=np.inf)


def _add_table_item(b: _Builder, table_xy, table_size, table_yaw) -> None:
    rng = b.rng
    size = np.array([rng.uniform(0.15, 0.4), rng.uniform(0.15, 0.4), rng.uniform(0.1, 0.45)])
    local = rng.uniform(-1, 1, 2) * (table_size[:2] / 2 - 0.25)
    cos, sin = np.cos(table_yaw), np.sin(table_yaw)
    xy = table_xy + np.array([cos * local[0] - sin * local[1], sin * local[0] + cos * local[1]])
    pattern = Pattern.BANDS if rng.uniform() < 0.5 else Pattern.PLAIN
    colour = b.colour((0.5, 0.9), (0.55, 0.95))
    accent = b.colour((0.5, 0.9), (0.3, 0.7))
    yaw = table_yaw + rng.uniform(-0.6, 0.6)
    b.add_block("object", xy, size, yaw, pattern, colour, accent, (0.2, 0.08), z0=table_size[2])


def _add_wall_prop(b: _Builder, config, path_points, placed, name, size, pattern, cell, half_room) -> None:
    """Furniture with its back to one of the four walls, kept clear of the paths and of each other."""
    rng = b.rng
    hx, hy = half_room
    gap = 0.0 if name == "door" else 0.02
    for _ in range(200):
        wall = int(rng.integers(4))  # back to the wall at y = -hy, y = +hy, x = +hx, x = -hx
        yaw = (0.0, np.pi, -np.pi / 2, np.pi / 2)[wall]
        run = (hx if wall < 2 else hy) - size[0] / 2 - 0.1
        along = rng.uniform(-run, run)
        depth_centre = (hy if wall < 2 else hx) - size[1] / 2 - gap
        spots = ((along, -depth_centre), (along, depth_centre), (depth_centre, along), (-depth_centre, along))
        xy = np.array(spots[wall])
        radius = float(np.hypot(size[0], size[1]) / 2)
        apart = all(np.linalg.norm(xy - other) > radius + r + 0.1 for other, r in placed)
        if apart and b.footprint_distance(path_points, xy, size, yaw) > config.clearance:
            break
    else:
        return
    placed.append((xy, radius))
    base = b.colour((0.25, 0.65), (0.35, 0.8))
    b.add_block(name, xy, size, yaw, pattern, base, b.colour((0.3, 0.7), (0.3, 0.8)), cell)


# Clutter: name, size ranges (along the path, across it, height; None = floor to ceiling), pattern, cell.
_INDOOR_CLUTTER = (
    ("pillar", ((0.25, 0.4), (0.25, 0.4), None), Pattern.PLAIN, (1.0, 1.0)),
    ("counter", ((1.0, 1.5), (0.45, 0.6), (0.9, 1.05)), Pattern.PANELS, (0.45, 1.0)),
    ("pillar", ((0.25, 0.4), (0.25, 0.4), None), Pattern.BRICKS, (0.25, 0.12)),
    ("stand", ((0.3, 0.4), (0.3, 0.4), (1.6, 1.8)), Pattern.BANDS, (1.0, 0.3)),
)
_OUTDOOR_CLUTTER = (
    ("facade", ((8.0, 12.0), (2.0, 3.0), (6.0, 10.0)), Pattern.FACADE, (2.8, 3.3)),
    ("pillar", ((0.4, 0.6), (0.4, 0.6), (3.5, 5.0)), Pattern.PLAIN, (1.0, 1.0)),
    ("pillar", ((0.4, 0.6), (0.4, 0.6), (3.5, 5.0)), Pattern.BRICKS, (0.5, 0.25)),
)


def _place_clutter(b: _Builder, config: ToyWorldConfig, paths: CameraPaths, path_points: np.ndarray) -> None:
    """`config.clutter` blocks just outside the training loop, `clutter_gap` from every path point.

    Spread over the four diagonals of the loop (block k near phase 45 + 90 (k mod 4) degrees); each
    stands beside the loop, turned along it, on the side away from the loop's centre; a block that
    would come closer than the least gap to a path, or overlap another block, is tried elsewhere
    (or left out after 50 tries).
    """
    rng = np.random.default_rng([config.seed, 3])
    templates = _OUTDOOR_CLUTTER if config.preset == "outdoor" else _INDOOR_CLUTTER
    least, most = config.clutter_gap
    loop = paths.train
    existing = [(c[:2], 2 * h, yaw) for c, h, yaw, solid in zip(b.centres, b.half_sizes, b.yaws, b.solid,
                                                                  strict=True) if solid]  # blocks so far
    for k in range(config.clutter):
        name, ranges, pattern, cell = templates[k % len(templates)]
        along, across = rng.uniform(*ranges[0]), rng.uniform(*ranges[1])
        height = config.room_height if ranges[2] is None else rng.uniform(*ranges[2])
        for _ in range(50):
            # Near a diagonal of the loop (45 + 90 j degrees, +-20), where B+ (the camera box grown by E_max)
            # reaches well past the loop; at the loop's extremes in x or y, B+ ends E_max beyond it.
            theta = np.radians(45.0 + 90.0 * (k % 4) + rng.uniform(-20.0, 20.0))
            point, ahead = loop.xy(np.array([theta, theta + 1e-4]))
            tangent = (ahead - point) / np.linalg.norm(ahead - point)
            outward = np.array([tangent[1], -tangent[0]])  # right of an anticlockwise walk
            if outward @ (point - np.asarray(loop.centre)) < 0:
                outward = -outward
            gap = rng.uniform(least, most) + 0.02
            xy = point + outward * (gap + across / 2)
            yaw = float(np.arctan2(tangent[1], tangent[0]))
            size = (along, across, height)
            clear = b.footprint_distance(path_points, xy, size, yaw) >= least
            if clear and all(_footprints_apart(b, (xy, size, yaw), other) for other in existing):
                break
        else:
            continue
        existing.append((xy, size, yaw))
        base = b.colour((0.15, 0.55), (0.45, 0.85))
        b.add_block(name, xy, size, yaw, pattern, base, b.colour((0.3, 0.7), (0.3, 0.7)), cell)


def _footprint_samples(xy, size, yaw, count: int = 9) -> np.ndarray:
    """(count^2, 2) points spread over a yawed rectangle (its outline included)."""
    u = np.linspace(-0.5, 0.5, count)
    local = np.stack(np.meshgrid(u * size[0], u * size[1], indexing="ij"), axis=-1).reshape(-1, 2)
    cos, sin = np.cos(yaw), np.sin(yaw)
    return np.asarray(xy) + local @ np.array([[cos, sin], [-sin, cos]])


def _footprints_apart(b: _Builder, first, second, gap: float = 0.05) -> bool:
    """Whether two (xy, size, yaw) footprints stay `gap` apart (each one's samples against the other)."""
    return (b.footprint_distance(_footprint_samples(*first), *second) > gap
            and b.footprint_distance(_footprint_samples(*second), *first) > gap)
