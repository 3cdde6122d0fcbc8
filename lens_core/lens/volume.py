"""The density volume: where the scene's matter is (LENS sec. 3.2).

B is the smallest axis-aligned box holding every training camera centre and B+ is B grown
by E_max on every side. A regular grid of spacing lambda_v = (smallest edge of B+) / r_v
fills B+; the density field is queried at every grid cell centre, in chunks, through a
callback `sigma_fn(points) -> density` (nerfacc style), and the dense cells are kept.
Those dense points are what the virtual cameras keep clear of.

Everything here is in SCENE coordinates (the frame of `Scene.poses`). `sigma_fn` takes
(N, 3) scene points and returns (N,) density per scene unit. E_max is given in metres and
converted with the scene's metric scale (metres per scene unit; None: scene units).

The threshold, in one of two forms:

- Opacity over a voxel edge (`opacity_threshold` = alpha_t, the presets' form): a cell is
  dense when alpha = 1 - exp(-sigma * lambda_v) > alpha_t, with sigma and lambda_v in the
  same length unit. sigma * lambda_v is an optical depth, unitless, so alpha does not
  change with the normalisation: scaling a scene by k divides sigma by k and multiplies
  lambda_v (a fraction of B+, which scales by k) by k. In scene units the test is
  sigma_scene > -ln(1 - alpha_t) / lambda_v_scene.
- Density (`opacity_threshold` None): sigma > t_sigma (`density_threshold`), the paper's
  sec. 3.2 form, in the density field's own units: per NeRF unit when the NeRF's
  `SceneNormalization` is passed (sigma_scene = sigma_nerf * scale, so the test is
  sigma_scene > t_sigma * scale), else per metre (converted with the metric scale) or per
  scene unit. For a nerf_pl import in its own units this keeps the paper's t_sigma = 20
  exactly. The two forms are the same test: sigma_nerf > t_sigma if and only if the
  opacity over the voxel edge in NeRF units exceeds 1 - exp(-t_sigma * lambda_v_nerf);
  `DensityVolume.opacity_threshold` reports that alpha for every volume.

The presets' alpha_t = 0.14 is the paper's t_sigma = 20 per metre on 7-Scenes at r_v = 128
written as an opacity: on the redkitchen subset B+ (cameras + 0.2 m) has a smallest edge of
0.949 m, lambda_v = 7.41 mm and 1 - exp(-20 x 0.00741) = 0.138.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from lens_core.cameras import SceneNormalization
from lens_core.stopping import StopFn, stop_if_asked

SigmaFn = Callable[[np.ndarray], np.ndarray]
"""(N, 3) scene points -> (N,) volume density per scene unit."""

VOLUME_FORMAT = "lens-density-volume"
VOLUME_VERSION = 1


class DensityVolumeError(ValueError):
    """The density volume cannot be built or read; the message names the field or file."""


@dataclass(frozen=True)
class DensityVolumeConfig:
    """How to sample the density field (LENS sec. 3.2; defaults are the paper's outdoor values)."""

    resolution: int = 128
    """r_v: grid cells along the smallest edge of B+ (lambda_v = smallest edge / r_v)."""
    density_threshold: float = 20.0
    """t_sigma (paper sec. 3.2), used when `opacity_threshold` is None: cells denser than this are kept;
    per NeRF unit when the NeRF's normalisation is given, else per metre (per scene unit without a metric scale)."""
    opacity_threshold: float | None = None
    """alpha_t in [0, 1): keep cells whose opacity over one voxel edge, 1 - exp(-sigma lambda_v), exceeds this
    (the same in any units); None: use `density_threshold`. The presets use 0.14 (the module docstring)."""
    box_margin: float = 1.0
    """E_max, metres (scene units when not metric): how far B+ extends past the camera box B."""
    chunk_size: int = 262_144
    """Points per `sigma_fn` call."""
    max_grid_points: int = 2**30
    """Refuse grids with more cells than this (a clear error instead of hours of queries)."""

    def __post_init__(self) -> None:
        if int(self.resolution) != self.resolution or self.resolution < 1:
            raise DensityVolumeError(f"resolution: must be a positive integer, got {self.resolution!r}")
        if not (np.isfinite(self.density_threshold) and self.density_threshold >= 0):
            raise DensityVolumeError(f"density_threshold: must be >= 0 and finite, got {self.density_threshold!r}")
        if self.opacity_threshold is not None and not 0.0 <= self.opacity_threshold < 1.0:
            raise DensityVolumeError(
                f"opacity_threshold: must lie in [0, 1) or be None, got {self.opacity_threshold!r}"
            )
        if not (np.isfinite(self.box_margin) and self.box_margin >= 0):
            raise DensityVolumeError(f"box_margin: must be >= 0 and finite, got {self.box_margin!r}")
        for name in ("chunk_size", "max_grid_points"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise DensityVolumeError(f"{name}: must be a positive integer, got {value!r}")


@dataclass(frozen=True, eq=False)
class VolumeGrid:
    """A regular grid of cubic cells; cell (i, j, k) has its centre at origin + (ijk + 0.5) * spacing."""

    origin: np.ndarray
    """(3,) lower corner of cell (0, 0, 0), scene coordinates."""
    spacing: float
    """lambda_v: cell edge, scene units."""
    shape: tuple[int, int, int]
    """Cells along x, y and z."""

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def cell_centres(self, indices: np.ndarray) -> np.ndarray:
        """(M, 3) integer cell indices -> (M, 3) scene points."""
        return self.origin + (np.asarray(indices, dtype=np.float64) + 0.5) * self.spacing

    def flat_centres(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """Cells start..stop-1 in C order: their (M, 3) int32 indices and (M, 3) centres."""
        ijk = np.stack(np.unravel_index(np.arange(start, stop), self.shape), axis=-1).astype(np.int32)  # (M, 3)
        return ijk, self.cell_centres(ijk)


@dataclass(frozen=True, eq=False)
class DensityVolume:
    """The dense cells of the grid over B+, in scene coordinates."""

    points: np.ndarray
    """(M, 3) float64 centres of the cells denser than the threshold."""
    densities: np.ndarray
    """(M,) float32 density of those cells, per scene unit."""
    voxel_indices: np.ndarray
    """(M, 3) int32 cell index of each point in `grid`."""
    grid: VolumeGrid
    """The sampling grid."""
    camera_box: np.ndarray
    """(2, 3) B: lower and upper corner of the training camera centres."""
    box: np.ndarray
    """(2, 3) B+: the camera box grown by the margin."""
    threshold: float
    """The density threshold applied, per scene unit."""
    margin: float
    """E_max in scene units."""
    metric_scale: float | None
    """Metres per scene unit used for the conversion, or None (values taken as scene units)."""
    config: DensityVolumeConfig
    """The configuration, in metric units as given."""

    def __len__(self) -> int:
        return self.points.shape[0]

    @property
    def opacity_threshold(self) -> float:
        """The threshold as an opacity over one voxel edge: alpha_t = 1 - exp(-threshold * lambda_v)."""
        return float(1.0 - np.exp(-self.threshold * self.grid.spacing))

    def occupancy(self) -> np.ndarray:
        """Boolean grid of `grid.shape`: True where the cell is dense."""
        occupied = np.zeros(self.grid.shape, dtype=bool)
        occupied[tuple(self.voxel_indices.T)] = True
        return occupied

    def save(self, path: str | Path) -> Path:
        """Write an `.npz` (plain arrays plus a JSON parameter string; loadable without pickle)."""
        path = Path(path)
        parameters = {
            "format": VOLUME_FORMAT,
            "version": VOLUME_VERSION,
            "threshold": self.threshold,
            "margin": self.margin,
            "metric_scale": self.metric_scale,
            "config": asdict(self.config),
        }
        with path.open("wb") as handle:
            np.savez_compressed(
                handle,
                points=self.points,
                densities=self.densities,
                voxel_indices=self.voxel_indices,
                grid_origin=self.grid.origin,
                grid_spacing=np.float64(self.grid.spacing),
                grid_shape=np.asarray(self.grid.shape, dtype=np.int64),
                camera_box=self.camera_box,
                box=self.box,
                parameters=np.asarray(json.dumps(parameters)),
            )
        return path

    @classmethod
    def load(cls, path: str | Path) -> DensityVolume:
        """Read a volume written by `save`; errors name the file and the field."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name] for name in data.files}
        except (OSError, ValueError) as exc:
            raise DensityVolumeError(f"{path}: not a density volume .npz ({exc})") from None
        required = ("points", "densities", "voxel_indices", "grid_origin", "grid_spacing", "grid_shape",
                    "camera_box", "box", "parameters")
        missing = [name for name in required if name not in arrays]
        if missing:
            raise DensityVolumeError(f"{path}: missing array(s) {missing}")
        try:
            parameters = json.loads(str(arrays["parameters"]))
        except json.JSONDecodeError as exc:
            raise DensityVolumeError(f"{path}: parameters: invalid JSON ({exc})") from None
        if parameters.get("format") != VOLUME_FORMAT or parameters.get("version") != VOLUME_VERSION:
            raise DensityVolumeError(f"{path}: parameters: expected format {VOLUME_FORMAT!r} version {VOLUME_VERSION}")
        points = arrays["points"].astype(np.float64)
        count = points.shape[0]
        for name, shape in (("points", (count, 3)), ("densities", (count,)), ("voxel_indices", (count, 3)),
                            ("grid_origin", (3,)), ("grid_shape", (3,)), ("camera_box", (2, 3)), ("box", (2, 3))):
            if arrays[name].shape != shape:
                raise DensityVolumeError(f"{path}: {name}: expected shape {shape}, got {arrays[name].shape}")
        grid = VolumeGrid(arrays["grid_origin"].astype(np.float64), float(arrays["grid_spacing"]),
                          tuple(int(s) for s in arrays["grid_shape"]))
        if count and (arrays["voxel_indices"].min() < 0 or np.any(arrays["voxel_indices"].max(axis=0) >= grid.shape)):
            raise DensityVolumeError(f"{path}: voxel_indices: outside the grid of shape {grid.shape}")
        return cls(
            points=points,
            densities=arrays["densities"].astype(np.float32),
            voxel_indices=arrays["voxel_indices"].astype(np.int32),
            grid=grid,
            camera_box=arrays["camera_box"].astype(np.float64),
            box=arrays["box"].astype(np.float64),
            threshold=float(parameters["threshold"]),
            margin=float(parameters["margin"]),
            metric_scale=parameters["metric_scale"],
            config=DensityVolumeConfig(**parameters["config"]),
        )


def camera_box(centres: np.ndarray) -> np.ndarray:
    """B (LENS sec. 3.2): (2, 3) lower and upper corner of the (N, 3) camera centres."""
    centres = np.asarray(centres, dtype=np.float64)
    if centres.ndim != 2 or centres.shape[1] != 3 or centres.shape[0] == 0:
        raise DensityVolumeError(f"camera centres: expected shape (N, 3) with N >= 1, got {centres.shape}")
    if not np.all(np.isfinite(centres)):
        raise DensityVolumeError("camera centres: NaN or infinite values")
    return np.stack([centres.min(axis=0), centres.max(axis=0)])


def grow_box(box: np.ndarray, margin: float) -> np.ndarray:
    """B+ = B grown by `margin` on every side; (2, 3) -> (2, 3)."""
    return np.asarray(box, dtype=np.float64) + np.array([[-margin], [margin]])


def smallest_edge(box: np.ndarray) -> float:
    """The smallest edge length of a (2, 3) box; an error when the box is flat."""
    edge = float(np.min(box[1] - box[0]))
    if not edge > 0:
        raise DensityVolumeError(
            f"box {box.tolist()}: has a zero-length edge (cameras on a plane or a line with no margin); "
            "set box_margin (E_max) > 0"
        )
    return edge


def volume_grid(box: np.ndarray, resolution: int) -> VolumeGrid:
    """A grid of spacing lambda_v = smallest edge / r_v covering B+, centred on it (LENS sec. 3.2)."""
    spacing = smallest_edge(box) / resolution
    extent = box[1] - box[0]
    shape = tuple(int(max(1, np.ceil(e / spacing - 1e-9))) for e in extent)
    origin = (box[0] + box[1]) / 2 - np.asarray(shape) * spacing / 2
    return VolumeGrid(origin=origin, spacing=spacing, shape=shape)


def planned_grid(train_centres: np.ndarray, config: DensityVolumeConfig, metric_scale: float | None) -> VolumeGrid:
    """The grid `build_density_volume` will query (to report its size before the long step)."""
    margin = SceneNormalization(metric_scale=metric_scale).metres_to_scene(config.box_margin)
    return volume_grid(grow_box(camera_box(train_centres), margin), config.resolution)


def scene_density_threshold(
    config: DensityVolumeConfig,
    spacing: float,
    metric_scale: float | None,
    nerf_normalization: SceneNormalization | None = None,
) -> float:
    """The density (per scene unit) above which a cell of edge `spacing` (lambda_v, scene units) is dense.

    Opacity form (LENS sec. 3.2 written per voxel): 1 - exp(-sigma lambda_v) > alpha_t
    <=> sigma > -ln(1 - alpha_t) / lambda_v. Density form: t_sigma per NeRF unit times the
    NeRF scale (NeRF units per scene unit) when `nerf_normalization` is given, else t_sigma
    per metre times the metric scale (metres per scene unit), else t_sigma itself.
    """
    if config.opacity_threshold is not None:
        return float(-np.log1p(-config.opacity_threshold) / spacing)
    if nerf_normalization is not None:
        return float(nerf_normalization.density_from_nerf(config.density_threshold))
    return float(SceneNormalization(metric_scale=metric_scale).density_metric_to_scene(config.density_threshold))


@dataclass(frozen=True)
class OccupancyAgreement:
    """A density volume against a known occupancy, cell by cell over the volume's grid."""

    dense_cells: int
    """Cells the volume keeps."""
    occupied_cells: int
    """Cells whose centre lies in matter."""
    true_positives: int
    """Cells both dense and occupied."""
    precision: float | None
    """true positives / dense cells (None without dense cells): how much of the volume is matter."""
    recall: float | None
    """true positives / occupied cells (None without matter in B+): how much of the matter the volume finds."""

    def as_dict(self) -> dict:
        return asdict(self)


def occupancy_agreement(
    volume: DensityVolume, occupied_fn: Callable[[np.ndarray], np.ndarray], chunk_size: int | None = None
) -> OccupancyAgreement:
    """Precision and recall of `volume` against `occupied_fn((N, 3) scene points) -> (N,) bool` at its cell centres.

    For a toy world `occupied_fn` is `ToyWorld.occupied`, the exact occupancy.
    """
    grid = volume.grid
    chunk = chunk_size or volume.config.chunk_size
    dense = volume.occupancy().reshape(-1)  # (cells,) C order, as flat_centres
    occupied_cells = true_positives = 0
    for start in range(0, grid.size, chunk):
        stop = min(start + chunk, grid.size)
        _, points = grid.flat_centres(start, stop)  # (C, 3)
        occupied = np.asarray(occupied_fn(points), dtype=bool).reshape(-1)
        if occupied.shape[0] != stop - start:
            raise DensityVolumeError(f"occupied_fn: returned {occupied.shape[0]} values for {stop - start} points")
        occupied_cells += int(occupied.sum())
        true_positives += int(np.sum(occupied & dense[start:stop]))
    dense_cells = int(dense.sum())
    return OccupancyAgreement(
        dense_cells=dense_cells,
        occupied_cells=occupied_cells,
        true_positives=true_positives,
        precision=None if dense_cells == 0 else true_positives / dense_cells,
        recall=None if occupied_cells == 0 else true_positives / occupied_cells,
    )


def query_density(sigma_fn: SigmaFn, points: np.ndarray) -> np.ndarray:
    """Call `sigma_fn` on (N, 3) points and check it returned N finite densities."""
    result = np.asarray(sigma_fn(points), dtype=np.float64)
    if result.size != points.shape[0] or result.ndim > 2:
        raise DensityVolumeError(f"sigma_fn: returned shape {result.shape} for {points.shape[0]} points, expected (N,)")
    result = result.reshape(-1)
    if not np.all(np.isfinite(result)):
        raise DensityVolumeError("sigma_fn: returned NaN or infinite densities")
    return result


def build_density_volume(
    sigma_fn: SigmaFn,
    train_centres: np.ndarray,
    config: DensityVolumeConfig = DensityVolumeConfig(),
    metric_scale: float | None = None,
    progress: bool | None = None,
    nerf_normalization: SceneNormalization | None = None,
    should_stop: StopFn | None = None,
) -> DensityVolume:
    """Query `sigma_fn` on the grid over B+ in chunks and keep the dense cells (`scene_density_threshold`).

    `train_centres` are the (N, 3) training camera centres in scene coordinates;
    `metric_scale` (metres per scene unit) converts E_max (and a per-metre t_sigma); None takes
    them as scene units. `nerf_normalization`: the NeRF's scene <-> NeRF transform, so that a
    density threshold (no `opacity_threshold`) is read per NeRF unit, as the paper's t_sigma.
    `progress`: a tqdm bar (None: only on a terminal). `should_stop()` is asked before each chunk
    (lens_core.stopping.Stopped).
    """
    margin = SceneNormalization(metric_scale=metric_scale).metres_to_scene(config.box_margin)
    box_b = camera_box(train_centres)
    box = grow_box(box_b, margin)
    grid = planned_grid(train_centres, config, metric_scale)
    threshold = scene_density_threshold(config, grid.spacing, metric_scale, nerf_normalization)
    if grid.size > config.max_grid_points:
        raise DensityVolumeError(
            f"density grid of {grid.shape} = {grid.size} cells exceeds max_grid_points={config.max_grid_points} "
            f"(B+ edges {np.round(box[1] - box[0], 6).tolist()}, resolution r_v={config.resolution}); "
            "lower the resolution or raise max_grid_points"
        )
    kept_indices, kept_densities = [], []
    starts = range(0, grid.size, config.chunk_size)
    for start in tqdm(starts, desc="density volume", unit="chunk", disable=None if progress is None else not progress):
        stop_if_asked(should_stop, f"the density volume (chunk {start // config.chunk_size + 1} of {len(starts)})")
        ijk, points = grid.flat_centres(start, min(start + config.chunk_size, grid.size))  # (C, 3)
        density = query_density(sigma_fn, points)  # (C,)
        dense = density > threshold
        kept_indices.append(ijk[dense])
        kept_densities.append(density[dense].astype(np.float32))
    voxel_indices = np.concatenate(kept_indices).reshape(-1, 3)
    return DensityVolume(
        points=grid.cell_centres(voxel_indices),
        densities=np.concatenate(kept_densities),
        voxel_indices=voxel_indices,
        grid=grid,
        camera_box=box_b,
        box=box,
        threshold=float(threshold),
        margin=float(margin),
        metric_scale=metric_scale,
        config=config,
    )
