"""NerfW: the coarse and fine fields, the per-image embeddings and the occupancy grid.

`NerfW(rays)` renders a `RayBatch` to a `RenderOutput`. Rays that carry a transient
embedding are rendered with the transient head (training, NeRF-W eq. 8-12); rays without
one render the static scene only (what novel views and LENS need).

Two sampling strategies (SamplingConfig.strategy):
- "hierarchical": N_c stratified samples through the coarse field, N_f importance samples
  from its weights, the union through the fine field (NeRF-W / nerf_pl). With an occupancy
  grid, samples in empty cells are not evaluated.
- "marching": fixed steps through the occupancy grid's occupied cells, one field, evaluated
  in blocks with early ray termination (the fast path).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from lens_core.nerf.config import NerfConfig
from lens_core.nerf.field import FieldOutputs, NerfWField, TransientOutputs
from lens_core.nerf.occupancy import OccupancyGrid
from lens_core.nerf.rays import RayBatch
from lens_core.nerf.rendering import composite, nerfw_weights, render_weights
from lens_core.nerf.sampling import RaySamples, hierarchical_samples, stratified_samples


@dataclass
class RenderOutput:
    """What rendering a batch of R rays gives."""

    rgb: Tensor
    """(R, 3) colour: static scene, or static + transient when the rays carry a transient embedding."""
    depth: Tensor
    """(R,) expected distance along the ray, NeRF units."""
    accumulation: Tensor
    """(R,) accumulated opacity sum_k w_k."""
    coarse_rgb: Tensor | None = None
    """(R, 3) colour of the coarse field (hierarchical sampling only)."""
    beta: Tensor | None = None
    """(R,) composited uncertainty beta_min + sum_k w^tau_k beta_k (NeRF-W eq. 12), transient only."""
    transient_density: Tensor | None = None
    """(M,) transient density at every evaluated fine sample, transient only (NeRF-W eq. 13)."""
    samples_evaluated: int = 0
    """Field evaluations spent on the batch (coarse + fine)."""
    weights: Tensor | None = None
    """(R, S) compositing weights of the fine samples (static + transient), for the distortion loss."""
    t: Tensor | None = None
    """(R, S) distances of the fine samples along their rays, NeRF units (0 weight where not evaluated)."""
    deltas: Tensor | None = None
    """(R, S) interval length of each fine sample, NeRF units."""


@dataclass
class DenseTransient:
    """Transient outputs scattered into the (R, S) sample layout."""

    density: Tensor
    """(R, S)"""
    rgb: Tensor
    """(R, S, 3)"""
    beta: Tensor
    """(R, S)"""
    evaluated_density: Tensor
    """(M,) transient density of the evaluated samples only (for the NeRF-W eq. 13 mean)."""


@dataclass
class DenseOutputs:
    """Field outputs on the (R, S) sample layout; unevaluated samples have density 0."""

    density: Tensor
    """(R, S)"""
    rgb: Tensor
    """(R, S, 3)"""
    transient: DenseTransient | None
    """Transient outputs, or None for a static render."""
    evaluated: int
    """Number of evaluated samples."""


class NerfW(nn.Module):
    """NeRF-W with one embedding row per training appearance id."""

    def __init__(self, config: NerfConfig, appearance_ids: Sequence[int], aabb: Sequence[float] | None = None) -> None:
        super().__init__()
        self.config = config
        self.appearance_ids = tuple(int(i) for i in appearance_ids)
        if len(set(self.appearance_ids)) != len(self.appearance_ids) or not self.appearance_ids:
            raise ValueError("model.appearance_ids: expected a non-empty list of distinct ids")
        self._row_of_id = {a: r for r, a in enumerate(self.appearance_ids)}
        fc = config.field
        box = None if aabb is None else tuple(float(v) for v in aabb)
        self.fine = NerfWField(fc, fc.appearance_dim, fc.transient_dim, box)
        self.coarse = NerfWField(fc, 0, 0, box) if config.sampling.strategy == "hierarchical" else None
        rows = len(self.appearance_ids)
        self.embedding_appearance = nn.Embedding(rows, fc.appearance_dim) if fc.appearance_dim else None
        self.embedding_transient = nn.Embedding(rows, fc.transient_dim) if fc.transient_dim else None
        self.occupancy: OccupancyGrid | None = None
        if config.occupancy.enabled:
            if aabb is None:
                raise ValueError("model: an occupancy grid needs the scene box (aabb)")
            self.occupancy = OccupancyGrid(aabb, config.occupancy.resolution)

    # ---- embeddings -------------------------------------------------------------------
    def rows_of(self, ids: Sequence[int] | Tensor) -> Tensor:
        """Appearance ids -> embedding rows; an unknown id raises KeyError naming it."""
        values = ids.tolist() if isinstance(ids, Tensor) else list(ids)
        try:
            rows = [self._row_of_id[int(a)] for a in values]
        except KeyError as exc:
            known = len(self._row_of_id)
            raise KeyError(f"appearance id {exc.args[0]} has no embedding (known: {known} ids)") from None
        return torch.tensor(rows, dtype=torch.long, device=self._device)

    def mixed_appearance(self, ids: Sequence[int], weights: Sequence[float]) -> Tensor | None:
        """sum_k w_k embedding_a[id_k] (N_a,), the appearance of an interpolation (LENS sec. 3.4)."""
        if self.embedding_appearance is None:
            return None
        w = torch.tensor([float(x) for x in weights], dtype=torch.float32, device=self._device)
        return (w[:, None] * self.embedding_appearance(self.rows_of(ids))).sum(dim=0)

    def mean_appearance(self) -> Tensor | None:
        """The mean appearance embedding (N_a,), used for views with no known appearance."""
        return None if self.embedding_appearance is None else self.embedding_appearance.weight.mean(dim=0)

    @property
    def _device(self) -> torch.device:
        return self.fine.density_head.weight.device

    # ---- density queries ----------------------------------------------------------------
    def static_density(self, points: Tensor) -> Tensor:
        """(N, 3) NeRF points -> (N,) static density of the fine field (occupancy grid, LENS volume)."""
        with self._autocast(points):
            return self.fine.density(points)

    @property
    def step_size(self) -> float:
        """Marching step in NeRF units (occupancy grid diagonal / march_steps)."""
        if self.occupancy is None:
            raise ValueError("model: no occupancy grid, so no marching step")
        return self.occupancy.diagonal / self.config.sampling.march_steps

    @torch.no_grad()
    def update_occupancy(self, generator: torch.Generator | None = None) -> None:
        """Refresh the occupancy grid from the current static density."""
        if self.occupancy is None:
            return
        oc = self.config.occupancy
        self.occupancy.update(
            self.static_density, self.step_size, oc.threshold, oc.ema_decay, oc.warmup_updates, generator
        )

    # ---- rendering ----------------------------------------------------------------------
    def forward(self, rays: RayBatch, perturb: bool = False, generator: torch.Generator | None = None) -> RenderOutput:
        """Render R rays; `perturb` jitters the samples (training)."""
        if self.config.sampling.strategy == "marching":
            return self._render_marching(rays, perturb, generator)
        return self._render_hierarchical(rays, perturb, generator)

    def _render_hierarchical(self, rays: RayBatch, perturb: bool, generator: torch.Generator | None) -> RenderOutput:
        sc = self.config.sampling
        assert self.coarse is not None
        stratified = stratified_samples(rays.near, rays.far, sc.coarse_samples, perturb, sc.last_delta, generator)
        coarse_samples = self._masked(rays, stratified)  # (R, N_c)
        coarse = self._evaluate(self.coarse, rays, coarse_samples, static_only=True)
        coarse_weights = render_weights(coarse.density, coarse_samples.deltas)  # (R, N_c)
        fine_samples = coarse_samples
        if sc.fine_samples > 0:
            fine_samples = self._masked(rays, hierarchical_samples(
                coarse_samples, coarse_weights, sc.fine_samples, not perturb, sc.last_delta, generator
            ))  # (R, N_c + N_f)
        fine = self._evaluate(self.fine, rays, fine_samples, static_only=False)
        output = self._composite(fine_samples, fine)
        output.coarse_rgb = composite(coarse_weights, coarse.rgb)
        output.samples_evaluated = coarse.evaluated + fine.evaluated
        return output

    def _render_marching(self, rays: RayBatch, perturb: bool, generator: torch.Generator | None) -> RenderOutput:
        assert self.occupancy is not None
        samples = self.occupancy.sampling(
            rays.origins, rays.directions, rays.near, rays.far, self.step_size, perturb, generator
        )
        fine = self._evaluate_terminating(rays, samples)
        output = self._composite(samples, fine)
        output.samples_evaluated = fine.evaluated
        return output

    def _masked(self, rays: RayBatch, samples: RaySamples) -> RaySamples:
        """The samples with those in empty occupancy cells marked as not evaluated (when there is a grid)."""
        if self.occupancy is None:
            return samples
        points = rays.origins[:, None, :] + samples.t[..., None] * rays.directions[:, None, :]  # (R, S, 3)
        occupied = self.occupancy.occupied(points.reshape(-1, 3)).reshape(samples.t.shape)
        return dataclasses.replace(samples, mask=occupied)

    def _query(
        self, field: NerfWField, rays: RayBatch, samples: RaySamples, rows: Tensor, cols: Tensor, static_only: bool
    ) -> FieldOutputs:
        """Evaluate `field` at the samples (rows, cols), each (M,)."""
        points = rays.points_at(rows, samples.t[rows, cols])  # (M, 3)
        if field.appearance_dim > 0 and rays.appearance is None:
            raise ValueError("rays: the model has appearance embeddings, so rays.appearance is required")
        appearance = rays.appearance if field.appearance_dim > 0 else None
        transient = None if static_only or not field.has_transient else rays.transient
        with self._autocast(points):
            return field(points, rows, rays.directions, appearance, transient)

    def _evaluate(self, field: NerfWField, rays: RayBatch, samples: RaySamples, static_only: bool) -> DenseOutputs:
        rows, cols = samples.evaluated()
        out = self._query(field, rays, samples, rows, cols, static_only)
        return _scatter(out, rows, cols, samples.shape)

    def _evaluate_terminating(self, rays: RayBatch, samples: RaySamples) -> DenseOutputs:
        """Evaluate the fine field block by block, dropping rays whose transmittance fell below
        `early_stop_transmittance` (early ray termination)."""
        sc = self.config.sampling
        assert samples.mask is not None
        limit = -math.log(sc.early_stop_transmittance) if sc.early_stop_transmittance > 0 else math.inf
        optical_depth = torch.zeros(samples.shape[0], device=samples.t.device)  # (R,) sum sigma delta so far
        rows_seen, cols_seen, outputs = [], [], []
        for start in range(0, samples.shape[1], sc.march_block):
            alive = optical_depth < limit  # (R,)
            block = samples.mask[:, start : start + sc.march_block] & alive[:, None]
            if not bool(block.any()):
                if not bool((samples.mask[:, start:] & alive[:, None]).any()):
                    break
                continue
            rows, cols = torch.nonzero(block, as_tuple=True)
            cols = cols + start
            out = self._query(self.fine, rays, samples, rows, cols, static_only=False)
            density = out.density if out.transient is None else out.density + out.transient.density
            optical_depth = optical_depth.index_add(0, rows, (density * samples.deltas[rows, cols]).detach())
            rows_seen.append(rows)
            cols_seen.append(cols)
            outputs.append(out)
        if not outputs:
            empty = torch.zeros(0, dtype=torch.long, device=samples.t.device)
            return _scatter(self._query(self.fine, rays, samples, empty, empty, False), empty, empty, samples.shape)
        return _scatter(_concat(outputs), torch.cat(rows_seen), torch.cat(cols_seen), samples.shape)

    def _composite(self, samples: RaySamples, dense: DenseOutputs) -> RenderOutput:
        if dense.transient is None:
            weights = render_weights(dense.density, samples.deltas)  # (R, S)
            return RenderOutput(
                rgb=composite(weights, dense.rgb), depth=composite(weights, samples.t), accumulation=weights.sum(-1),
                weights=weights, t=samples.t, deltas=samples.deltas,
            )
        w = nerfw_weights(dense.density, dense.transient.density, samples.deltas)  # NeRF-W eq. 8-9
        rgb = composite(w.static, dense.rgb) + composite(w.transient, dense.transient.rgb)
        beta = composite(w.transient, dense.transient.beta) + self.config.field.beta_min  # NeRF-W eq. 12
        return RenderOutput(
            rgb=rgb,
            depth=composite(w.combined, samples.t),
            accumulation=w.combined.sum(-1),
            beta=beta,
            transient_density=dense.transient.evaluated_density,
            weights=w.combined,
            t=samples.t,
            deltas=samples.deltas,
        )

    def _autocast(self, reference: Tensor) -> contextlib.AbstractContextManager:
        if not self.config.autocast_bf16:
            return contextlib.nullcontext()
        return torch.autocast(device_type=reference.device.type, dtype=torch.bfloat16)


def _scatter(out: FieldOutputs, rows: Tensor, cols: Tensor, shape: tuple[int, int]) -> DenseOutputs:
    """Flat per-sample outputs -> (R, S) tensors with zeros where nothing was evaluated."""

    def dense(values: Tensor) -> Tensor:
        base = values.new_zeros(shape + tuple(values.shape[1:]))
        return base.index_put((rows, cols), values)

    transient = None
    if out.transient is not None:
        t = out.transient
        transient = DenseTransient(dense(t.density), dense(t.rgb), dense(t.beta), evaluated_density=t.density)
    return DenseOutputs(
        density=dense(out.density), rgb=dense(out.rgb), transient=transient, evaluated=int(rows.numel())
    )


def _concat(outputs: list[FieldOutputs]) -> FieldOutputs:
    transient = None
    if outputs[0].transient is not None:
        parts = [o.transient for o in outputs if o.transient is not None]
        transient = TransientOutputs(
            density=torch.cat([p.density for p in parts]),
            rgb=torch.cat([p.rgb for p in parts]),
            beta=torch.cat([p.beta for p in parts]),
        )
    return FieldOutputs(
        density=torch.cat([o.density for o in outputs]), rgb=torch.cat([o.rgb for o in outputs]), transient=transient
    )
