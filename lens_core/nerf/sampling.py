"""Where the fields are queried: stratified and hierarchical importance sampling (NeRF sec. 5.2).

Samples live in a dense (R, S) layout: `t` is where a sample is evaluated, `deltas` the
length of ray it stands for, and `mask` marks the samples that are evaluated at all
(False = known empty, for example skipped by the occupancy grid, density taken as 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class RaySamples:
    """S samples on each of R rays."""

    t: Tensor
    """(R, S) distance of each sample along its ray, increasing along S."""
    deltas: Tensor
    """(R, S) length of the interval each sample stands for (delta_k in NeRF-W eq. 8)."""
    mask: Tensor | None = None
    """(R, S) bool, True where the sample is evaluated; None: every sample is."""

    @property
    def shape(self) -> tuple[int, int]:
        return (self.t.shape[0], self.t.shape[1])

    def evaluated(self) -> tuple[Tensor, Tensor]:
        """(rows, cols) indices of the evaluated samples, each (M,)."""
        if self.mask is None:
            rows, cols = self.shape
            grid = torch.meshgrid(
                torch.arange(rows, device=self.t.device), torch.arange(cols, device=self.t.device), indexing="ij"
            )
            return grid[0].reshape(-1), grid[1].reshape(-1)
        rows_idx, cols_idx = torch.nonzero(self.mask, as_tuple=True)
        return rows_idx, cols_idx


def deltas_to_next(t: Tensor, last_delta: float) -> Tensor:
    """(R, S) -> (R, S) gaps to the next sample; the last gets `last_delta` (nerf_pl uses 1e2)."""
    gaps = t[:, 1:] - t[:, :-1]  # (R, S - 1)
    return torch.cat([gaps, torch.full_like(t[:, :1], last_delta)], dim=-1)


def stratified_samples(
    near: Tensor, far: Tensor, count: int, perturb: bool, last_delta: float, generator: torch.Generator | None = None
) -> RaySamples:
    """`count` samples evenly spaced in [near, far]; with `perturb`, each is jittered within its bin.

    near, far: (R,). The bins are bounded by the midpoints between the even positions, as nerf_pl.
    """
    steps = torch.linspace(0.0, 1.0, count, device=near.device)  # (S,)
    t = near[:, None] * (1.0 - steps) + far[:, None] * steps  # (R, S)
    if perturb:
        mids = 0.5 * (t[:, 1:] + t[:, :-1])  # (R, S - 1)
        upper = torch.cat([mids, t[:, -1:]], dim=-1)
        lower = torch.cat([t[:, :1], mids], dim=-1)
        u = torch.rand(t.shape, generator=generator, device=t.device)
        t = lower + (upper - lower) * u
    return RaySamples(t=t, deltas=deltas_to_next(t, last_delta))


def importance_positions(
    bins: Tensor, weights: Tensor, count: int, deterministic: bool, generator: torch.Generator | None = None,
    eps: float = 1e-5,
) -> Tensor:
    """Inverse-transform sampling of the piecewise-constant pdf given by `weights` on `bins`.

    bins: (R, B + 1) edges; weights: (R, B) (detached coarse weights). Returns (R, count)
    positions. Deterministic sampling uses u = linspace(0, 1, count), as nerf_pl in testing.
    """
    weights = weights + eps  # no zero-probability bin (nerf_pl)
    pdf = weights / weights.sum(dim=-1, keepdim=True)  # (R, B)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, dim=-1)], dim=-1)  # (R, B + 1)
    rays = bins.shape[0]
    if deterministic:
        u = torch.linspace(0.0, 1.0, count, device=bins.device).expand(rays, count).contiguous()
    else:
        u = torch.rand((rays, count), generator=generator, device=bins.device)
    above = torch.searchsorted(cdf, u, right=True).clamp(max=cdf.shape[-1] - 1)  # (R, count)
    below = (above - 1).clamp(min=0)
    cdf_below, cdf_above = torch.gather(cdf, 1, below), torch.gather(cdf, 1, above)
    bins_below, bins_above = torch.gather(bins, 1, below), torch.gather(bins, 1, above)
    denom = cdf_above - cdf_below
    denom = torch.where(denom < eps, torch.ones_like(denom), denom)
    return bins_below + (u - cdf_below) / denom * (bins_above - bins_below)


def hierarchical_samples(
    coarse: RaySamples, coarse_weights: Tensor, count: int, deterministic: bool, last_delta: float,
    generator: torch.Generator | None = None,
) -> RaySamples:
    """The fine samples: the coarse ones plus `count` drawn from the coarse weights, sorted (NeRF eq. 5).

    As nerf_pl: bins are the midpoints of the coarse samples and the first and last weights
    are left out.
    """
    mids = 0.5 * (coarse.t[:, 1:] + coarse.t[:, :-1])  # (R, N_c - 1)
    extra = importance_positions(mids, coarse_weights[:, 1:-1].detach(), count, deterministic, generator)
    t, _ = torch.sort(torch.cat([coarse.t, extra.detach()], dim=-1), dim=-1)  # (R, N_c + N_f)
    return RaySamples(t=t, deltas=deltas_to_next(t, last_delta))
