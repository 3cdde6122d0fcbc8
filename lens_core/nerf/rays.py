"""Rays as torch tensors in NeRF coordinates, with per-ray bounds and embeddings."""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor


@dataclass
class RayBatch:
    """A batch of R rays in NeRF coordinates (scene coordinates after `SceneNormalization`)."""

    origins: Tensor
    """(R, 3) ray origins."""
    directions: Tensor
    """(R, 3) unit ray directions."""
    near: Tensor
    """(R,) distance along the ray where sampling starts."""
    far: Tensor
    """(R,) distance along the ray where sampling ends."""
    appearance: Tensor | None = None
    """(R, N_a) appearance embedding of each ray's image (or a mix of rows), None without appearance."""
    transient: Tensor | None = None
    """(R, N_tau) transient embedding; given only while training (rendering is static-only)."""

    def __len__(self) -> int:
        return self.origins.shape[0]

    def select(self, index: Tensor | slice) -> RayBatch:
        """The rays at `index` (a slice, integer or boolean index tensor)."""
        return RayBatch(
            origins=self.origins[index],
            directions=self.directions[index],
            near=self.near[index],
            far=self.far[index],
            appearance=None if self.appearance is None else self.appearance[index],
            transient=None if self.transient is None else self.transient[index],
        )

    def to(self, device: torch.device | str) -> RayBatch:
        return replace(
            self,
            origins=self.origins.to(device),
            directions=self.directions.to(device),
            near=self.near.to(device),
            far=self.far.to(device),
            appearance=None if self.appearance is None else self.appearance.to(device),
            transient=None if self.transient is None else self.transient.to(device),
        )

    def points_at(self, rows: Tensor, t: Tensor) -> Tensor:
        """(M, 3) points at distances t (M,) along rays `rows` (M,)."""
        return self.origins[rows] + t[:, None] * self.directions[rows]
