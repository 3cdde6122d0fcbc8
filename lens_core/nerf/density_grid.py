"""One density query per checkpoint, two uses: the renderer's empty-space skipping and LENS's density volume.

The fast renderer's occupancy grid (lens_core.nerf.occupancy) and LENS's density volume (lens_core.lens.volume,
sec. 3.2) are both the NeRF's static density sampled on a regular grid and thresholded as an opacity. So the
density is queried once, when a checkpoint is written: `query_density_grid` takes one jittered sample of the
static density in every cell of a cube of `resolution`^3 cells over the model's box (NeRF coordinates), and
`DensityGrid.save` stores it beside the weights (`density_grid.safetensors` + `density_grid.json`). Then:
- render workers install it as their occupancy (`install_occupancy`): the cells are max-pooled onto the
  occupancy grid's resolution, so each renderer cell takes the largest of (resolution / occupancy
  resolution)^3 samples, and thresholded with the same rule as the grid's training updates;
- the poses stage builds the LENS volume from it (`DensityGrid.scene_sigma_fn`: the density of the cell a
  point falls in, per scene unit) instead of querying the network r_v^3 times.
The lookup is only as fine as the grid's cells; bench/density_grid.py measures what each use costs and saves.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from lens_core.cameras import SceneNormalization
from lens_core.checkpoint_files import write_atomic

GRID_FILE = "density_grid.safetensors"
GRID_METADATA = "density_grid.json"
GRID_FORMAT = "lens-density-grid"
GRID_VERSION = 1
POOLINGS = ("max", "mean")


class DensityGridError(ValueError):
    """A stored density grid cannot be read or does not fit the model; the message names the file and field."""


@dataclass(frozen=True, eq=False)
class DensityGrid:
    """The static density of one checkpoint on a cube of cells over its box, NeRF coordinates."""

    aabb: np.ndarray
    """(6,) xmin, ymin, zmin, xmax, ymax, zmax: the model's box (its occupancy grid's)."""
    density: np.ndarray
    """(R, R, R) float32 static density per NeRF unit, one jittered sample per cell, index (x, y, z)."""
    step: int
    """Training step of the checkpoint it was queried from."""
    seed: int
    """Seed of the jitter."""

    @property
    def resolution(self) -> int:
        return int(self.density.shape[0])

    def cell_of(self, points_nerf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) NeRF points -> (N, 3) clamped cell indices and (N,) bool inside the box."""
        low, high = self.aabb[:3], self.aabb[3:]
        unit = (np.asarray(points_nerf, dtype=np.float64) - low) / (high - low)  # (N, 3), [0, 1) inside
        inside = np.all((unit >= 0) & (unit < 1), axis=-1)
        return np.clip((unit * self.resolution).astype(np.int64), 0, self.resolution - 1), inside

    def density_at(self, points_nerf: np.ndarray) -> np.ndarray:
        """(N, 3) NeRF points -> (N,) the density of the cell each falls in (0 outside the box), per NeRF unit."""
        cells, inside = self.cell_of(points_nerf)
        return np.where(inside, self.density[cells[:, 0], cells[:, 1], cells[:, 2]], 0.0)

    def cell_edge_scene(self, normalization: SceneNormalization) -> float:
        """The longest edge of a cell, scene units."""
        return float(np.max((self.aabb[3:] - self.aabb[:3]) / self.resolution) / normalization.scale)

    def scene_sigma_fn(self, normalization: SceneNormalization) -> Callable[[np.ndarray], np.ndarray]:
        """A LENS `sigma_fn`: (N, 3) scene points -> (N,) density per scene unit (density_from_nerf)."""

        def sigma(points_scene: np.ndarray) -> np.ndarray:
            points = np.asarray(points_scene, dtype=np.float64)
            if points.ndim != 2 or points.shape[1] != 3:
                raise ValueError(f"points: expected shape (N, 3), got {points.shape}")
            return normalization.density_from_nerf(self.density_at(normalization.points_to_nerf(points)))

        return sigma

    def pooled(self, resolution: int, pooling: str = "max") -> np.ndarray:
        """(resolution^3,) flat, x-major: the largest ("max") or the mean ("mean") density of the cells that fall in
        each coarser cell."""
        if self.resolution % resolution:
            raise DensityGridError(f"{GRID_METADATA}: resolution {self.resolution} is not a multiple of the "
                                   f"occupancy grid's {resolution}")
        if pooling not in POOLINGS:
            raise DensityGridError(f"pooling: must be one of {', '.join(POOLINGS)}, got {pooling!r}")
        k = self.resolution // resolution
        blocks = self.density.reshape(resolution, k, resolution, k, resolution, k)
        return getattr(blocks, pooling)(axis=(1, 3, 5)).reshape(-1)

    def save(self, folder: str | Path) -> Path:
        """Write the grid into a checkpoint folder (safetensors + JSON); returns the tensor file."""
        folder = Path(folder)
        tensors = {"density": torch.from_numpy(np.ascontiguousarray(self.density, dtype=np.float32))}
        write_atomic(folder / GRID_FILE, lambda tmp: save_file(tensors, str(tmp)))
        metadata = {"format": GRID_FORMAT, "version": GRID_VERSION, "aabb": [float(v) for v in self.aabb],
                    "step": self.step, "seed": self.seed, "resolution": self.resolution}
        write_atomic(folder / GRID_METADATA, lambda tmp: tmp.write_text(json.dumps(metadata, indent=2) + "\n"))
        return folder / GRID_FILE

    @classmethod
    def load(cls, folder: str | Path) -> DensityGrid | None:
        """The grid stored in a checkpoint folder, or None when it has none; DensityGridError when damaged."""
        folder = Path(folder)
        if not (folder / GRID_METADATA).is_file():
            return None
        try:
            metadata = json.loads((folder / GRID_METADATA).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DensityGridError(f"{folder / GRID_METADATA}: not JSON ({exc})") from None
        if metadata.get("format") != GRID_FORMAT or metadata.get("version") != GRID_VERSION:
            raise DensityGridError(f"{folder / GRID_METADATA}: expected format {GRID_FORMAT!r} version {GRID_VERSION}")
        try:
            density = load_file(str(folder / GRID_FILE))["density"].numpy()
        except (OSError, KeyError, RuntimeError, SafetensorError) as exc:
            raise DensityGridError(f"{folder / GRID_FILE}: density: cannot be read ({exc})") from None
        resolution = int(metadata.get("resolution", -1))
        if density.shape != (resolution,) * 3:
            raise DensityGridError(f"{folder / GRID_FILE}: density: expected shape {(resolution,) * 3}, got "
                                   f"{tuple(density.shape)}")
        aabb = np.asarray(metadata.get("aabb", []), dtype=np.float64)
        if aabb.shape != (6,) or not np.all(aabb[3:] > aabb[:3]):
            raise DensityGridError(f"{folder / GRID_METADATA}: aabb: expected 6 numbers, max above min")
        return cls(aabb=aabb, density=density, step=int(metadata.get("step", 0)), seed=int(metadata.get("seed", 0)))


def stored_density_grid(folder: str | Path, step: int) -> DensityGrid | None:
    """The grid stored in a checkpoint folder for the weights of `step`; None when there is none or it is from
    another step (the weights trained on after it was queried)."""
    grid = DensityGrid.load(folder)
    return grid if grid is not None and grid.step == step else None


@torch.no_grad()
def sample_density_grid(sigma_fn: Callable[[torch.Tensor], torch.Tensor], aabb: np.ndarray, resolution: int,
                        step: int = 0, seed: int = 0, device: torch.device | str = "cpu",
                        chunk: int = 65536) -> DensityGrid:
    """One jittered sample of sigma_fn ((N, 3) NeRF points -> (N,) density) per cell of a resolution^3 cube over
    aabb. The jitter comes from a generator seeded with `seed`, so the same density gives the same grid."""
    if resolution < 1:
        raise DensityGridError(f"resolution: must be positive, got {resolution}")
    box = torch.as_tensor(np.asarray(aabb, dtype=np.float64)).reshape(6)
    generator = torch.Generator().manual_seed(seed)
    cells = resolution**3
    out = torch.empty(cells, dtype=torch.float32)
    size = (box[3:] - box[:3]) / resolution  # (3,) cell edges
    for start in range(0, cells, chunk):
        flat = torch.arange(start, min(start + chunk, cells))
        ijk = torch.stack([flat // (resolution * resolution), (flat // resolution) % resolution,
                           flat % resolution], dim=-1).double()  # (M, 3), x-major like OccupancyGrid
        points = box[:3] + (ijk + torch.rand(ijk.shape, generator=generator, dtype=torch.float64)) * size
        out[start:start + len(flat)] = sigma_fn(points.float().to(device)).float().cpu()
    return DensityGrid(aabb=box.numpy(), density=out.reshape(resolution, resolution, resolution).numpy(),
                       step=step, seed=seed)


def query_density_grid(model, resolution: int, step: int = 0, seed: int = 0, chunk: int = 65536) -> DensityGrid:
    """The static density of a NerfW with an occupancy grid, on a resolution^3 cube over its box (its device)."""
    if model.occupancy is None:
        raise DensityGridError("model: has no occupancy grid, so no box to query")
    return sample_density_grid(model.static_density, model.occupancy.aabb.detach().cpu().numpy(), resolution,
                               step, seed, model.occupancy.aabb.device, chunk)


@torch.no_grad()
def install_occupancy(model, grid: DensityGrid, pooling: str = "max") -> float:
    """Make `grid` the model's occupancy: pooled onto the occupancy resolution ("max", the default, skips no cell
    in which any sample was dense; "mean" estimates the cell's opacity from its mean density), then occupied where
    the opacity over one marching step exceeds min(threshold, mean opacity), as OccupancyGrid.update decides.
    Returns the occupied fraction."""
    if model.occupancy is None:
        raise DensityGridError("model: has no occupancy grid to install the density into")
    occupancy = model.occupancy
    if not np.allclose(grid.aabb, occupancy.aabb.detach().cpu().numpy(), rtol=1e-6, atol=1e-6):
        raise DensityGridError(f"{GRID_METADATA}: aabb: {grid.aabb.tolist()} is not the model's box")
    density = torch.from_numpy(grid.pooled(occupancy.resolution, pooling)).to(occupancy.density.device)
    alpha = 1.0 - torch.exp(-density.clamp(min=0) * model.step_size)
    cut = min(model.config.occupancy.threshold, float(alpha.mean()))
    occupancy.density.copy_(density)
    occupancy.occupancy.copy_(alpha > cut)
    return occupancy.occupied_fraction
