"""Virtual cameras: where to render new views and how to point them (LENS sec. 3.3).

Candidate camera centres sit on a regular grid inside B+ (the training camera box grown
by E_max) with spacing = (smallest edge of B+) / r_i: a 2D grid on the plane fitted to
the training centres outdoors, a 3D grid indoors. A candidate is dropped when it is
closer than d_sigma to a dense point of the density volume or farther than d_max from
every training camera centre (two KD-trees). While fewer than n remain, r_{i+1} = r_i +
sigma_r. Of the survivors exactly n are kept, spread evenly over space. Each virtual
camera copies the rotation of its nearest training camera and turns about its own x, y
and z axes by angles drawn from U[-theta/2, theta/2].

All positions are in scene coordinates; the config's distances are metres, converted with
the scene's metric scale (metres per scene unit; None: the values are scene units).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lens_core.cameras import SceneNormalization, camera_centres, check_poses, perturb_rotations
from lens_core.lens.volume import DensityVolume, camera_box, grow_box, smallest_edge
from lens_core.stopping import StopFn, stop_if_asked


class VirtualCameraError(ValueError):
    """Virtual cameras cannot be placed as asked; the message names n, the parameters and the best count."""


@dataclass(frozen=True)
class VirtualCameraConfig:
    """Virtual camera placement (LENS sec. 3.3; defaults are the paper's outdoor values)."""

    grid_dimensions: int = 2
    """2: candidates on the PCA plane of the training centres (outdoor); 3: a 3D grid in B+ (indoor)."""
    box_margin: float = 1.0
    """E_max, metres: B+ is the training camera box grown by this on every side."""
    min_density_distance: float = 1.0
    """d_sigma, metres: candidates closer than this to a dense point are dropped."""
    max_train_distance: float = 8.0
    """d_max, metres: candidates farther than this from every training camera are dropped."""
    initial_ratio: float = 1.0
    """r_0: the first grid has spacing = smallest edge of B+ / r_0."""
    ratio_step: float = 1.0
    """sigma_r: r_{i+1} = r_i + sigma_r while fewer than n candidates survive."""
    max_ratio: float = 256.0
    """Give up (VirtualCameraError) once r_i would pass this."""
    max_candidates: int = 8_000_000
    """Give up (VirtualCameraError) before building a candidate grid larger than this."""
    rotation_range_deg: float = 15.0
    """theta, degrees: each Euler angle of the perturbation is drawn from U[-theta/2, theta/2]."""
    views_per_image: float = 5.0
    """n = views_per_image x the number of real training images."""
    density_pruning: bool = True
    """False skips the density volume pruning (the paper's ablation); d_max still applies."""

    def __post_init__(self) -> None:
        if self.grid_dimensions not in (2, 3):
            raise VirtualCameraError(f"grid_dimensions: must be 2 (plane) or 3 (volume), got {self.grid_dimensions!r}")
        for name in ("box_margin", "min_density_distance", "rotation_range_deg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise VirtualCameraError(f"{name}: must be >= 0 and finite, got {value!r}")
        for name in ("max_train_distance", "initial_ratio", "ratio_step", "max_ratio", "views_per_image"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise VirtualCameraError(f"{name}: must be > 0 and finite, got {value!r}")
        if int(self.max_candidates) != self.max_candidates or self.max_candidates < 1:
            raise VirtualCameraError(f"max_candidates: must be a positive integer, got {self.max_candidates!r}")

    def scene_distances(self, metric_scale: float | None) -> CameraDistances:
        """E_max, d_sigma and d_max in scene units (metres / metric_scale; unchanged when None)."""
        units = SceneNormalization(metric_scale=metric_scale)
        return CameraDistances(
            margin=units.metres_to_scene(self.box_margin),
            min_density_distance=units.metres_to_scene(self.min_density_distance),
            max_train_distance=units.metres_to_scene(self.max_train_distance),
        )


@dataclass(frozen=True)
class CameraDistances:
    """The config's distances in scene units."""

    margin: float
    """E_max."""
    min_density_distance: float
    """d_sigma."""
    max_train_distance: float
    """d_max."""


@dataclass(frozen=True, eq=False)
class CameraPlane:
    """The plane outdoor candidates lie on: through the mean training centre, normal pointing up."""

    origin: np.ndarray
    """(3,) mean training camera centre."""
    axes: np.ndarray
    """(2, 3) orthonormal in-plane directions (the first along the cameras' largest spread)."""
    normal: np.ndarray
    """(3,) unit normal."""


@dataclass(frozen=True, eq=False)
class CandidateGrid:
    """Candidate camera centres of one grid."""

    points: np.ndarray
    """(M, 3) scene coordinates."""
    cells: np.ndarray
    """(M, D) non-negative integer grid coordinates (D = 2 on a plane, 3 in space)."""
    spacing: float
    """Grid spacing, scene units."""
    ratio: float
    """r_i: spacing = smallest edge of B+ / r_i."""


@dataclass(frozen=True, eq=False)
class PrunedCandidates:
    """Which candidates survive pruning, and their nearest training camera."""

    keep: np.ndarray
    """(M,) bool."""
    nearest_train: np.ndarray
    """(M,) int64 index of the nearest training camera (meaningful where `keep`)."""


@dataclass(frozen=True, eq=False)
class VirtualCameras:
    """The placed and oriented virtual cameras, in scene coordinates."""

    positions: np.ndarray
    """(n, 3) camera centres."""
    poses: np.ndarray
    """(n, 4, 4) camera-to-world, OpenCV axes."""
    nearest_train: np.ndarray
    """(n,) index into the training poses of the camera whose rotation was copied."""
    perturbation_rad: np.ndarray
    """(n, 3) angles (a, b, c): R_virtual = R_nearest @ Rx(a) Ry(b) Rz(c)."""
    grid_ratio: float
    """The final r_i."""
    spacing: float
    """The final candidate grid spacing, scene units."""
    candidate_count: int
    """Candidates that survived pruning on the final grid (>= n)."""
    iterations: int
    """How many grids were tried."""
    box: np.ndarray
    """(2, 3) B+."""
    plane: CameraPlane | None
    """The candidate plane (2D layout) or None (3D layout)."""
    density_pruned: bool
    """Whether the density volume was used."""
    seed: int
    """The seed the selection and orientations were drawn with."""

    def __len__(self) -> int:
        return self.positions.shape[0]


def estimate_up(train_poses: np.ndarray) -> np.ndarray | None:
    """World up from OpenCV cameras: minus the mean camera y axis (image down), or None if it cancels out."""
    down = np.asarray(train_poses, dtype=np.float64)[:, :3, 1].mean(axis=0)
    norm = float(np.linalg.norm(down))
    return None if norm < 1e-3 else -down / norm


def fit_camera_plane(centres: np.ndarray, up: np.ndarray | None = None) -> CameraPlane:
    """PCA plane through the mean of the (N, 3) centres (LENS sec. 3.3, outdoor).

    The normal is the direction of least variance. When the two smallest variances are
    within a factor 4 (cameras on a line, or a single camera) PCA cannot tell the plane, so
    the normal is then the `up` hint projected onto those two directions. The normal is
    turned to point along `up`. The in-plane axes follow the world axes least aligned with
    the normal (x and y for a z-up plane), so that the grid lines up with the box B+.
    """
    centres = np.asarray(centres, dtype=np.float64)
    origin = centres.mean(axis=0)
    variances, vectors = np.linalg.eigh(np.cov((centres - origin).T, bias=True).reshape(3, 3))  # ascending
    normal = vectors[:, 0]
    if up is not None:
        if variances[1] <= 4 * variances[0] + 1e-12:
            in_span = vectors[:, :2] @ (vectors[:, :2].T @ up)
            if np.linalg.norm(in_span) > 1e-6:
                normal = in_span / np.linalg.norm(in_span)
        if normal @ up < 0:
            normal = -normal
    world_axis = np.eye(3)[min(np.argsort(np.abs(normal))[:2])]
    first = world_axis - (world_axis @ normal) * normal  # |normal . world_axis| <= 1/sqrt(2), so never zero
    first = first / np.linalg.norm(first)
    return CameraPlane(origin=origin, axes=np.stack([first, np.cross(normal, first)]), normal=normal)


def _centred_steps(extent: np.ndarray, spacing: float) -> np.ndarray:
    """Cells of `spacing` that fit in each extent (at least one)."""
    return np.maximum(1, np.floor(np.asarray(extent) / spacing + 1e-9)).astype(np.int64)


def _grid_offsets(counts: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Integer cells (M, D) of a grid with `counts` cells per axis and their offsets from its centre."""
    cells = np.stack(np.meshgrid(*[np.arange(c) for c in counts], indexing="ij"), axis=-1).reshape(-1, len(counts))
    return cells, (cells - (counts - 1) / 2) * spacing  # (M, D), (M, D)


def candidate_grid(
    box: np.ndarray, ratio: float, plane: CameraPlane | None = None, max_candidates: int | None = None
) -> CandidateGrid:
    """Candidate centres in B+ with spacing = smallest edge of B+ / r_i (LENS sec. 3.3).

    3D (plane None): the centres of the cells that fit in B+, centred in it. 2D: the same on
    `plane`, over the rectangle that B+ projects to, keeping the points inside B+.
    Raises VirtualCameraError when the grid would hold more than `max_candidates` points.
    """
    box = np.asarray(box, dtype=np.float64)
    spacing = smallest_edge(box) / ratio
    if plane is None:
        counts = _centred_steps(box[1] - box[0], spacing)
    else:
        corners = np.stack(np.meshgrid(*box.T, indexing="ij"), axis=-1).reshape(8, 3)
        corners_uv = (corners - plane.origin) @ plane.axes.T  # (8, 2)
        counts = _centred_steps(corners_uv.max(axis=0) - corners_uv.min(axis=0), spacing)
    total = int(np.prod(counts))
    if max_candidates is not None and total > max_candidates:
        raise VirtualCameraError(
            f"candidate grid at r_i={ratio:g} has {counts.tolist()} = {total} points, "
            f"over max_candidates={max_candidates}"
        )
    cells, offsets = _grid_offsets(counts, spacing)
    if plane is None:
        return CandidateGrid(points=(box[0] + box[1]) / 2 + offsets, cells=cells, spacing=spacing, ratio=ratio)
    centre_uv = (corners_uv.max(axis=0) + corners_uv.min(axis=0)) / 2
    points = plane.origin + (centre_uv + offsets) @ plane.axes  # (M, 3)
    tolerance = 1e-9 * float(np.max(box[1] - box[0]))
    inside = np.all((points >= box[0] - tolerance) & (points <= box[1] + tolerance), axis=1)
    return CandidateGrid(points=points[inside], cells=cells[inside], spacing=spacing, ratio=ratio)


def _as_tree(points_or_tree: np.ndarray | cKDTree) -> cKDTree:
    if isinstance(points_or_tree, cKDTree):
        return points_or_tree
    points = np.asarray(points_or_tree, dtype=np.float64).reshape(-1, 3)
    return cKDTree(points, balanced_tree=False, compact_nodes=False)  # unbalanced: 3x faster to build


def prune_candidates(
    points: np.ndarray,
    train_centres: np.ndarray | cKDTree,
    dense_points: np.ndarray | cKDTree | None,
    min_density_distance: float,
    max_train_distance: float,
) -> PrunedCandidates:
    """Drop candidates farther than d_max from every training centre or closer than d_sigma to a dense point.

    LENS sec. 3.3. Distances in scene units; trees may be passed prebuilt (they are reused
    across grid refinements). `dense_points` None skips the density test. Both queries are
    bounded KD-tree searches (`distance_upper_bound`), so a candidate costs about a
    logarithmic walk however many dense points there are.
    """
    points = np.asarray(points, dtype=np.float64)  # (M, 3)
    train_tree = _as_tree(train_centres)
    bound = np.nextafter(max_train_distance, np.inf)
    train_distance, nearest = train_tree.query(points, k=1, distance_upper_bound=bound)  # (M,), (M,)
    keep = train_distance <= max_train_distance
    if dense_points is not None and min_density_distance > 0:
        dense_tree = _as_tree(dense_points)
        if dense_tree.n:
            candidates = np.flatnonzero(keep)
            dense_distance, _ = dense_tree.query(points[candidates], k=1, distance_upper_bound=min_density_distance)
            keep[candidates[dense_distance < min_density_distance]] = False
    return PrunedCandidates(keep=keep, nearest_train=np.where(keep, nearest, -1).astype(np.int64))


def morton_order(cells: np.ndarray) -> np.ndarray:
    """Indices that sort (M, D) non-negative integer cells along the Z-order (Morton) curve.

    Falls back to row-major order when the interleaved code would not fit in 63 bits.
    """
    cells = np.asarray(cells, dtype=np.int64)
    dims = cells.shape[1]
    bits = int(cells.max()).bit_length() if cells.size else 0
    if bits * dims > 63:
        return np.lexsort(cells.T[::-1])
    code = np.zeros(cells.shape[0], dtype=np.uint64)
    unsigned = cells.astype(np.uint64)
    for bit in range(bits):
        for axis in range(dims):
            code |= ((unsigned[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(bit * dims + axis)
    return np.argsort(code, kind="stable")


def select_uniform(cells: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly `count` of the (M, D) grid cells, spread evenly over space; returns sorted row indices.

    Stratified sampling along a space-filling curve: the cells are put in Z-order, the
    curve is cut into `count` runs of floor(M / count) or ceil(M / count) consecutive cells
    (each a compact patch of space; which runs are the longer ones is drawn at random, so
    that the gaps do not line up into missing grid rows), and one cell is drawn from each
    run with `rng`. So every patch of the grid keeps its share of cameras, and the same
    seed gives the same cells.
    """
    total = cells.shape[0]
    if count > total:
        raise VirtualCameraError(f"select_uniform: asked for {count} of {total} cells")
    order = morton_order(cells)
    lengths = np.full(count, total // count, dtype=np.int64)  # (count,) cells per run
    lengths[rng.choice(count, total % count, replace=False)] += 1
    starts = np.cumsum(lengths) - lengths  # run k is order[starts[k]:starts[k] + lengths[k]]
    picks = starts + np.floor(rng.random(count) * lengths).astype(np.int64)
    return np.sort(order[picks])


@dataclass(frozen=True, eq=False)
class PlacedCameras:
    """The outcome of `place_virtual_cameras`."""

    positions: np.ndarray
    """(n, 3) chosen centres."""
    nearest_train: np.ndarray
    """(n,) nearest training camera of each."""
    cells: np.ndarray
    """(n, D) the grid cells of the chosen centres."""
    grid: CandidateGrid
    """The final candidate grid."""
    candidate_count: int
    """Survivors of pruning on that grid."""
    iterations: int
    """Grids tried."""


def place_virtual_cameras(
    train_centres: np.ndarray,
    count: int,
    config: VirtualCameraConfig,
    dense_points: np.ndarray | None,
    rng: np.random.Generator,
    metric_scale: float | None = None,
    plane: CameraPlane | None = None,
    should_stop: StopFn | None = None,
) -> PlacedCameras:
    """Refine the candidate grid until `count` candidates survive pruning, then keep `count` of them.

    LENS sec. 3.3: r_0, r_{i+1} = r_i + sigma_r, up to `config.max_ratio` and
    `config.max_candidates`; past either a VirtualCameraError names n, the parameters and
    the best count reached. `plane` is the 2D candidate plane (required when
    `config.grid_dimensions` is 2). `should_stop()` is asked before each grid (lens_core.stopping.Stopped).
    """
    if int(count) != count or count < 1:
        raise VirtualCameraError(f"n: must be a positive integer, got {count!r}")
    if config.grid_dimensions == 2 and plane is None:
        raise VirtualCameraError("grid_dimensions=2 needs the candidate plane (fit_camera_plane)")
    distances = config.scene_distances(metric_scale)
    box = grow_box(camera_box(train_centres), distances.margin)
    train_tree = _as_tree(train_centres)
    dense_tree = None if dense_points is None else _as_tree(dense_points)
    ratio, iterations, best, best_ratio = float(config.initial_ratio), 0, 0, float(config.initial_ratio)
    while True:
        stop_if_asked(should_stop, f"the virtual camera placement (grid {iterations + 1})")
        stop = None
        if ratio > config.max_ratio * (1 + 1e-12):
            stop = f"r_i would pass max_ratio={config.max_ratio:g}"
        else:
            try:
                grid = candidate_grid(box, ratio, plane if config.grid_dimensions == 2 else None, config.max_candidates)
            except VirtualCameraError as exc:
                stop = str(exc)
        if stop is not None:
            raise VirtualCameraError(
                f"cannot place n={count} virtual cameras: {stop}; best was {best} candidate(s) at r_i={best_ratio:g} "
                f"after {iterations} grid(s) (d_sigma={distances.min_density_distance:g}, "
                f"d_max={distances.max_train_distance:g}, E_max={distances.margin:g} scene units; "
                f"r_0={config.initial_ratio:g}, sigma_r={config.ratio_step:g}, {config.grid_dimensions}D grid, "
                f"density pruning {'on' if dense_tree is not None else 'off'}). "
                "Lower n or d_sigma, or raise d_max, max_ratio or max_candidates"
            )
        iterations += 1
        pruned = prune_candidates(grid.points, train_tree, dense_tree,
                                  distances.min_density_distance, distances.max_train_distance)
        survivors = np.flatnonzero(pruned.keep)
        if len(survivors) > best:
            best, best_ratio = len(survivors), ratio
        if len(survivors) >= count:
            break
        ratio += config.ratio_step
    chosen = survivors[select_uniform(grid.cells[survivors], count, rng)]
    return PlacedCameras(
        positions=grid.points[chosen],
        nearest_train=pruned.nearest_train[chosen],
        cells=grid.cells[chosen],
        grid=grid,
        candidate_count=len(survivors),
        iterations=iterations,
    )


def orient_virtual_cameras(
    positions: np.ndarray,
    train_poses: np.ndarray,
    nearest_train: np.ndarray,
    rotation_range_deg: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Copy each nearest training rotation, then perturb it per camera axis by U[-theta/2, theta/2].

    LENS sec. 3.3. Returns the (n, 4, 4) poses and the (n, 3) angles in radians with
    R_virtual = R_nearest @ Rx(a) Ry(b) Rz(c) (`perturb_rotations`).
    """
    base = np.array(np.asarray(train_poses, dtype=np.float64)[nearest_train], copy=True)  # (n, 4, 4)
    base[:, :3, 3] = positions
    return perturb_rotations(base, np.radians(rotation_range_deg), rng)


def virtual_camera_count(train_count: int, views_per_image: float) -> int:
    """n = views per image x real training images (LENS: 5x outdoor, 10x indoor), at least 1."""
    return max(1, int(round(views_per_image * train_count)))


def generate_virtual_cameras(
    train_poses: np.ndarray,
    density_volume: DensityVolume | None,
    config: VirtualCameraConfig = VirtualCameraConfig(),
    n: int | None = None,
    seed: int = 0,
    metric_scale: float | None = None,
    should_stop: StopFn | None = None,
) -> VirtualCameras:
    """Place n virtual cameras for the (N, 4, 4) training poses and orient them (LENS sec. 3.3).

    `density_volume` None (or `config.density_pruning` False) skips the density test, the
    paper's ablation. `n` None means `virtual_camera_count(N, config.views_per_image)`.
    `metric_scale` is metres per scene unit (None: distances are scene units); it must
    match the volume's. The same seed gives the same cameras: the selection and the
    orientations draw from separate streams spawned from it. `should_stop` as in `place_virtual_cameras`.
    """
    try:
        train_poses = check_poses(train_poses, "train_poses")
    except ValueError as exc:
        raise VirtualCameraError(str(exc)) from None
    if density_volume is not None and density_volume.metric_scale != metric_scale:
        raise VirtualCameraError(
            f"metric_scale={metric_scale} differs from the density volume's {density_volume.metric_scale}"
        )
    count = virtual_camera_count(len(train_poses), config.views_per_image) if n is None else n
    centres = camera_centres(train_poses)
    plane = fit_camera_plane(centres, estimate_up(train_poses)) if config.grid_dimensions == 2 else None
    use_density = density_volume is not None and config.density_pruning
    selection_rng, rotation_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    placed = place_virtual_cameras(centres, count, config, density_volume.points if use_density else None,
                                   selection_rng, metric_scale, plane, should_stop)
    poses, angles = orient_virtual_cameras(placed.positions, train_poses, placed.nearest_train,
                                           config.rotation_range_deg, rotation_rng)
    return VirtualCameras(
        positions=placed.positions,
        poses=poses,
        nearest_train=placed.nearest_train,
        perturbation_rad=angles,
        grid_ratio=placed.grid.ratio,
        spacing=placed.grid.spacing,
        candidate_count=placed.candidate_count,
        iterations=placed.iterations,
        box=grow_box(camera_box(centres), config.scene_distances(metric_scale).margin),
        plane=plane,
        density_pruned=use_density,
        seed=seed,
    )
