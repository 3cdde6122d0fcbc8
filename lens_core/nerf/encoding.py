"""Positional encoding, laid out exactly as kwea123/nerf_pl's `Embedding`.

gamma(x) = [x, sin(2^0 x), cos(2^0 x), sin(2^1 x), cos(2^1 x), ..., sin(2^(N-1) x), cos(2^(N-1) x)]
(NeRF eq. 4 without the pi factor, as nerf_pl; 3 + 6 N channels for a 3-vector).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class FrequencyEncoding(nn.Module):
    """gamma(x) for (..., in_dim) inputs -> (..., in_dim * (1 + 2 N))."""

    def __init__(self, frequencies: int, in_dim: int = 3) -> None:
        super().__init__()
        self.frequencies = frequencies
        self.in_dim = in_dim
        bands = 2.0 ** torch.arange(frequencies, dtype=torch.float32)  # (N,)
        self.register_buffer("bands", bands, persistent=False)

    @property
    def out_dim(self) -> int:
        return self.in_dim * (1 + 2 * self.frequencies)

    def forward(self, x: Tensor) -> Tensor:
        scaled = x[..., None, :] * self.bands[:, None]  # (..., N, in_dim)
        sin_cos = torch.stack([torch.sin(scaled), torch.cos(scaled)], dim=-2)  # (..., N, 2, in_dim)
        return torch.cat([x, sin_cos.flatten(start_dim=-3)], dim=-1)  # (..., in_dim (1 + 2N))


class _GatherRows(torch.autograd.Function):
    """table[index] whose backward is one index_add_ (much faster on CPUs than embedding's backward)."""

    @staticmethod
    def forward(ctx, table: Tensor, index: Tensor) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(index)
        ctx.rows = table.shape[0]
        return table.index_select(0, index)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:  # type: ignore[override]
        (index,) = ctx.saved_tensors
        out = grad.new_zeros((ctx.rows, grad.shape[1]))
        return out.index_add_(0, index, grad), None


class HashGridEncoding(nn.Module):
    """Multiresolution hash encoding (Instant-NGP, Mueller et al. 2022, sec. 3), in plain torch.

    L levels with resolutions N_l = floor(N_min * b^l), b = (N_max / N_min)^(1 / (L - 1)).
    Points are mapped into the unit cube by `aabb`; at each level the F features stored at the
    8 corners of the enclosing cell are interpolated trilinearly. A level with at most 2^T
    corner points indexes them densely, a finer one hashes them (Instant-NGP eq. 4):
    h(x) = (x_1 * 1 XOR x_2 * 2654435761 XOR x_3 * 805459861) mod 2^T.
    Output: (N, L * F), level by level.
    """

    PRIMES = (1, 2654435761, 805459861)

    def __init__(self, aabb: tuple[float, ...] | Tensor, levels: int, features: int, log2_table: int,
                 base_resolution: int, max_resolution: int) -> None:
        super().__init__()
        self.levels, self.features = levels, features
        growth = (max_resolution / base_resolution) ** (1.0 / max(levels - 1, 1))
        resolutions = [int(base_resolution * growth**level) for level in range(levels)]
        sizes = [min(2**log2_table, (res + 1) ** 3) for res in resolutions]
        offsets = [sum(sizes[:level]) for level in range(levels)]
        dense = [(res + 1) ** 3 <= size for res, size in zip(resolutions, sizes, strict=True)]
        self.register_buffer("aabb", torch.as_tensor(aabb, dtype=torch.float32).reshape(6), persistent=False)
        self.register_buffer("resolutions", torch.tensor(resolutions, dtype=torch.int32), persistent=False)
        self.register_buffer("offsets", torch.tensor(offsets, dtype=torch.int32), persistent=False)
        self.register_buffer("dense", torch.tensor(dense), persistent=False)
        self.register_buffer("masks", torch.tensor(sizes, dtype=torch.int32).sub(1)[:, None, None, None],
                             persistent=False)  # (L, 1, 1, 1): 2^T - 1 for the hashed levels
        # The primes as int32 (2654435761 wraps to its two's complement, the same product modulo 2^32).
        primes = [p - 2**32 if p >= 2**31 else p for p in self.PRIMES]
        self._primes = primes
        self.table = nn.Parameter(torch.empty(sum(sizes), features).uniform_(-1e-4, 1e-4))

    @property
    def out_dim(self) -> int:
        return self.levels * self.features

    def forward(self, x: Tensor) -> Tensor:
        n = x.shape[0]
        unit = ((x.float() - self.aabb[:3]) / (self.aabb[3:] - self.aabb[:3])).clamp(0.0, 1.0)  # (N, 3)
        scaled = unit[:, None, :] * self.resolutions[:, None].float()  # (N, L, 3)
        cell = torch.minimum(scaled.floor().int(), self.resolutions[:, None] - 1)  # (N, L, 3) int32
        frac = scaled - cell.float()  # (N, L, 3)
        # Per axis, the two corner coordinates (cell, cell + 1) and their trilinear weights: (N, L, 3, 2).
        coords = torch.stack([cell, cell + 1], dim=-1)
        weights = torch.stack([1.0 - frac, frac], dim=-1)
        index = self._corner_index(coords) + self.offsets[:, None, None, None]  # (N, L, 2, 2, 2)
        weight = weights[:, :, 0, :, None, None] * weights[:, :, 1, None, :, None] * weights[:, :, 2, None, None, :]
        values = _GatherRows.apply(self.table, index.reshape(-1).long()).reshape(n, self.levels, 8, self.features)
        return (weight.reshape(n, self.levels, 8, 1) * values).sum(dim=2).reshape(n, self.out_dim)  # (N, L F)

    def _corner_index(self, coords: Tensor) -> Tensor:
        """(N, L, 3, 2) int32 corner coordinates per axis -> (N, L, 2, 2, 2) table index within each level.

        The hash runs in int32 arithmetic: products wrap modulo 2^32 as in the uint32 original, and
        the table sizes are powers of two, so `& (size - 1)` is the modulo.
        """
        x, y, z = coords[:, :, 0], coords[:, :, 1], coords[:, :, 2]  # (N, L, 2)
        side = (self.resolutions + 1)[:, None]  # (L, 1)
        dense = x[:, :, :, None, None] + (side * y)[:, :, None, :, None] + (side * side * z)[:, :, None, None, :]
        hx, hy, hz = (x * self._primes[0], y * self._primes[1], z * self._primes[2])
        hashed = (hx[:, :, :, None, None] ^ hy[:, :, None, :, None] ^ hz[:, :, None, None, :]) & self.masks
        return torch.where(self.dense[:, None, None, None], dense, hashed)
