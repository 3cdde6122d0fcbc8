"""Occupancy grid for empty-space skipping (nerfacc's OccGridEstimator, in plain torch).

A cubic grid of res^3 cells over an axis-aligned box in NeRF coordinates keeps a running
estimate of each cell's density, updated from the field's own static density queries
(`update(sigma_fn)`, the same density function that LENS's density volume reads). A cell is
occupied when its opacity over one marching step exceeds a threshold. `sampling(...)`
marches rays in fixed steps through the box and keeps only samples in occupied cells;
`occupied(points)` masks arbitrary samples (used by the hierarchical sampler). Early ray
termination happens in the model, which evaluates the kept samples block by block.
The grid follows the static density only, so transient matter (NeRF-W's per-image head)
can only appear inside cells that the static scene occupies; points outside the box are empty.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

from lens_core.nerf.sampling import RaySamples

SigmaFn = Callable[[Tensor], Tensor]
"""(N, 3) NeRF-space points -> (N,) density."""


class OccupancyGrid(nn.Module):
    """Binary occupancy of res^3 cells over `aabb` = (xmin, ymin, zmin, xmax, ymax, zmax)."""

    def __init__(self, aabb: Tensor | tuple[float, ...], resolution: int) -> None:
        super().__init__()
        aabb = torch.as_tensor(aabb, dtype=torch.float32).reshape(6)
        if not torch.all(aabb[3:] > aabb[:3]):
            raise ValueError(f"occupancy.aabb: max corner must exceed min corner, got {aabb.tolist()}")
        self.resolution = resolution
        self.register_buffer("aabb", aabb)
        self.register_buffer("density", torch.full((resolution**3,), -1.0))  # -1: never queried
        self.register_buffer("occupancy", torch.ones(resolution**3, dtype=torch.bool))
        self.register_buffer("updates", torch.zeros((), dtype=torch.int64))

    @property
    def diagonal(self) -> float:
        return float(torch.linalg.norm(self.aabb[3:] - self.aabb[:3]))

    @property
    def occupied_fraction(self) -> float:
        return float(self.occupancy.float().mean())

    def cell_index(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """(N, 3) points -> (N,) flat cell index (clamped) and (N,) bool inside the box."""
        unit = (points - self.aabb[:3]) / (self.aabb[3:] - self.aabb[:3])  # (N, 3) in [0, 1) inside
        inside = torch.all((unit >= 0) & (unit < 1), dim=-1)
        ijk = (unit * self.resolution).long().clamp(0, self.resolution - 1)  # (N, 3)
        flat = (ijk[:, 0] * self.resolution + ijk[:, 1]) * self.resolution + ijk[:, 2]
        return flat, inside

    def occupied(self, points: Tensor) -> Tensor:
        """(N, 3) -> (N,) bool: inside the box and in an occupied cell."""
        flat, inside = self.cell_index(points)
        return inside & self.occupancy[flat]

    def cell_centres(self, cells: Tensor, jitter: Tensor | None = None) -> Tensor:
        """(N,) flat cell indices -> (N, 3) points; `jitter` (N, 3) in [0, 1) moves them within the cell."""
        res = self.resolution
        ijk = torch.stack([cells // (res * res), (cells // res) % res, cells % res], dim=-1).float()  # (N, 3)
        frac = torch.full_like(ijk, 0.5) if jitter is None else jitter
        return self.aabb[:3] + (ijk + frac) / res * (self.aabb[3:] - self.aabb[:3])

    @torch.no_grad()
    def update(
        self, sigma_fn: SigmaFn, step_size: float, threshold: float, ema_decay: float = 0.95,
        warmup_updates: int = 16, generator: torch.Generator | None = None, chunk: int = 65536,
    ) -> None:
        """Query `sigma_fn` at one jittered point per selected cell and refresh the occupancy.

        During warm-up every cell is queried; afterwards a random quarter of all cells plus a
        random quarter's worth of the occupied ones (nerfacc). density <- max(decay * density,
        sigma); occupied <- 1 - exp(-density * step) > min(threshold, mean opacity).
        """
        cells = self._cells_to_update(warmup_updates, generator)
        jitter = torch.rand((cells.shape[0], 3), generator=generator, device=self.aabb.device)
        points = self.cell_centres(cells, jitter)  # (M, 3)
        sigma = torch.cat([sigma_fn(points[i : i + chunk]).float() for i in range(0, points.shape[0], chunk)])
        self.density[cells] = torch.maximum(self.density[cells] * ema_decay, sigma)
        alpha = 1.0 - torch.exp(-self.density.clamp(min=0) * step_size)  # (res^3,)
        cut = min(threshold, float(alpha[self.density >= 0].mean()))
        self.occupancy.copy_(alpha > cut)
        self.updates += 1

    def _cells_to_update(self, warmup_updates: int, generator: torch.Generator | None) -> Tensor:
        n_cells, device = self.density.shape[0], self.aabb.device
        if int(self.updates) < warmup_updates:
            return torch.arange(n_cells, device=device)
        quarter = n_cells // 4
        uniform = torch.randint(0, n_cells, (quarter,), generator=generator, device=device)
        occupied = torch.nonzero(self.occupancy, as_tuple=True)[0]
        if occupied.numel() > 0:
            count = min(quarter, occupied.numel())
            pick = torch.randint(0, occupied.numel(), (count,), generator=generator, device=device)
            uniform = torch.cat([uniform, occupied[pick]])
        return torch.unique(uniform)

    def ray_box_bounds(self, origins: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        """(R,) entry and exit distances of each ray through the box (slab test); exit < entry: a miss."""
        safe = torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
        t_lo = (self.aabb[:3] - origins) / safe  # (R, 3)
        t_hi = (self.aabb[3:] - origins) / safe
        entry = torch.minimum(t_lo, t_hi).amax(dim=-1)
        exit_ = torch.maximum(t_lo, t_hi).amin(dim=-1)
        return entry, exit_

    def sampling(
        self, origins: Tensor, directions: Tensor, near: Tensor, far: Tensor, step_size: float,
        perturb: bool = False, generator: torch.Generator | None = None, skip_empty: bool = True,
    ) -> RaySamples:
        """March each ray in steps of `step_size` within [near, far] and the box; keep occupied samples.

        Returns samples compacted to the left: row r holds its kept samples in order, the
        rest masked out. With perturb, each ray's steps are shifted by one U[0, step) offset.
        skip_empty=False keeps every step inside the box (the same marching, no skipping).
        """
        entry, exit_ = self.ray_box_bounds(origins, directions)
        start, stop = torch.maximum(near, entry), torch.minimum(far, exit_)  # (R,)
        span = (stop - start).clamp(min=0)
        steps = max(1, math.ceil(float(span.max()) / step_size)) if span.numel() else 1
        if perturb:
            offset = torch.rand(start.shape, generator=generator, device=start.device) * step_size
        else:
            offset = torch.full_like(start, 0.5 * step_size)
        k = torch.arange(steps, device=start.device, dtype=start.dtype)  # (K,)
        t = start[:, None] + offset[:, None] + k * step_size  # (R, K)
        keep = t < stop[:, None]
        if skip_empty:
            points = origins[:, None, :] + t[..., None] * directions[:, None, :]  # (R, K, 3)
            keep = keep & self.occupied(points.reshape(-1, 3)).reshape(t.shape)
        return compact_samples(t, keep, step_size)


def compact_samples(t: Tensor, keep: Tensor, step_size: float) -> RaySamples:
    """Move the kept samples of each row to the left, in order, and drop all-empty columns."""
    width = max(1, int(keep.sum(dim=-1).max())) if keep.numel() else 1
    order = torch.argsort((~keep).to(torch.uint8), dim=-1, stable=True)[:, :width]  # (R, S)
    t_kept = torch.gather(t, 1, order)
    mask = torch.gather(keep, 1, order)
    return RaySamples(t=t_kept, deltas=torch.full_like(t_kept, step_size), mask=mask)
