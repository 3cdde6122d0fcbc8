"""The NeRF-W field: static density and colour, plus the optional transient head.

Layer for layer the nerf_pl `NeRF` module (PhotoTourism branch `nerfw`), with names that
say what each layer is; `nerf_pl.NERF_PL_FIELD_NAMES` maps nerf_pl's names onto these.
- trunk: D Linear+ReLU layers on gamma(x); layer i in `skips` reads cat([gamma(x), h]).
- density_head: Linear(W, 1) + Softplus -> static density sigma (NeRF-W eq. 5).
- feature_head: Linear(W, W), no activation -> z(t).
- colour_hidden: Linear(W + dir + N_a, W/2) + ReLU on cat([z, gamma(d), l_a]);
  colour_head: Linear(W/2, 3) + Sigmoid -> static colour c_i (NeRF-W eq. 6).
- transient head on cat([z, l_tau]): Linear+ReLU layers, then transient density (Softplus),
  transient colour (Sigmoid) and raw uncertainty beta (Softplus) (NeRF-W eq. 10-11).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from lens_core.nerf.config import FieldConfig
from lens_core.nerf.encoding import FrequencyEncoding, HashGridEncoding


@dataclass
class TransientOutputs:
    """Per-sample transient quantities (NeRF-W eq. 10-11)."""

    density: Tensor
    """(N,) transient density sigma^tau."""
    rgb: Tensor
    """(N, 3) transient colour c^tau."""
    beta: Tensor
    """(N,) uncertainty before compositing (beta_min is added after compositing, as nerf_pl)."""


@dataclass
class FieldOutputs:
    """Per-sample outputs of a field."""

    density: Tensor
    """(N,) static density sigma."""
    rgb: Tensor
    """(N, 3) static colour."""
    transient: TransientOutputs | None
    """Transient outputs, when the field has a transient head and an embedding was given."""


class NerfWField(nn.Module):
    """One NeRF-W MLP. `appearance_dim` / `transient_dim` = 0 gives nerf_pl's coarse model."""

    def __init__(
        self, config: FieldConfig, appearance_dim: int, transient_dim: int, aabb: tuple[float, ...] | None = None
    ) -> None:
        super().__init__()
        self.config = config
        self.appearance_dim = appearance_dim
        self.transient_dim = transient_dim
        self.position_encoding: FrequencyEncoding | HashGridEncoding
        if config.position_encoding == "hash":
            if aabb is None:
                raise ValueError("field: the hash-grid encoding needs the scene box (aabb)")
            self.position_encoding = HashGridEncoding(
                aabb, config.hash_levels, config.hash_features, config.hash_log2_table, config.hash_base_resolution,
                config.hash_max_resolution,
            )
        else:
            self.position_encoding = FrequencyEncoding(config.position_frequencies)
        self.direction_encoding = FrequencyEncoding(config.direction_frequencies)
        pos_dim, width = self.position_encoding.out_dim, config.width
        self.trunk = nn.ModuleList(
            nn.Linear(pos_dim if i == 0 else width + (pos_dim if i in config.skips else 0), width)
            for i in range(config.depth)
        )
        self.density_head = nn.Linear(width, 1)
        self.feature_head = nn.Linear(width, width)
        self.colour_hidden = nn.Linear(width + self.direction_encoding.out_dim + appearance_dim, config.colour_width)
        self.colour_head = nn.Linear(config.colour_width, 3)
        self.transient_layers = nn.ModuleList()
        if transient_dim > 0:
            t_width = config.transient_width
            self.transient_layers.extend(
                nn.Linear(width + transient_dim if i == 0 else t_width, t_width) for i in range(config.transient_depth)
            )
            self.transient_density_head = nn.Linear(t_width, 1)
            self.transient_colour_head = nn.Linear(t_width, 3)
            self.transient_beta_head = nn.Linear(t_width, 1)

    @property
    def has_transient(self) -> bool:
        return self.transient_dim > 0

    def _trunk(self, points: Tensor) -> Tensor:
        encoded = self.position_encoding(points)  # (N, 3 + 6 L)
        h = encoded
        for i, layer in enumerate(self.trunk):
            if i in self.config.skips:
                h = torch.cat([encoded, h], dim=-1)
            h = F.relu(layer(h))
        return h  # (N, W)

    def density(self, points: Tensor) -> Tensor:
        """(N, 3) NeRF-space points -> (N,) static density (what the occupancy grid and LENS query)."""
        return self._activate(self.density_head(self._trunk(points))).float()

    def _activate(self, raw: Tensor) -> Tensor:
        """(N, 1) density head output -> (N,) sigma = softplus(raw + density_bias) (NeRF-W eq. 5)."""
        return F.softplus(raw + self.config.density_bias).squeeze(-1)

    def forward(
        self, points: Tensor, rows: Tensor, directions: Tensor, appearance: Tensor | None = None,
        transient: Tensor | None = None,
    ) -> FieldOutputs:
        """Evaluate M samples at `points` (M, 3) on the rays `rows` (M,).

        directions (R, 3) unit, appearance (R, N_a), transient (R, N_tau) are per ray. The
        direction and embedding parts of the first colour / transient layer are linear in
        per-ray inputs, so they are computed once per ray and gathered (the same function as
        cat([z, gamma(d), l_a]) through one Linear, with fewer operations).
        """
        h = self._trunk(points)  # (M, W)
        density = self._activate(self.density_head(h))  # (M,)
        features = self.feature_head(h)  # (M, W)
        ray_inputs = [self.direction_encoding(directions)]  # (R, 3 + 6 L_d)
        if self.appearance_dim > 0:
            if appearance is None:
                raise ValueError("field: this field needs an appearance embedding per ray")
            ray_inputs.append(appearance)
        colour_in = _split_linear(self.colour_hidden, features, torch.cat(ray_inputs, dim=-1), rows)
        rgb = torch.sigmoid(self.colour_head(F.relu(colour_in)))  # (M, 3)
        transient_out = None
        if self.has_transient and transient is not None:
            transient_out = self._transient(features, transient, rows)
        return FieldOutputs(density=density.float(), rgb=rgb.float(), transient=transient_out)

    def _transient(self, features: Tensor, embedding: Tensor, rows: Tensor) -> TransientOutputs:
        first, *rest = self.transient_layers
        h = F.relu(_split_linear(first, features, embedding, rows))  # cat([z, l_tau]) through layer 0
        for layer in rest:
            h = F.relu(layer(h))
        return TransientOutputs(
            density=F.softplus(self.transient_density_head(h)).squeeze(-1).float(),
            rgb=torch.sigmoid(self.transient_colour_head(h)).float(),
            beta=F.softplus(self.transient_beta_head(h)).squeeze(-1).float(),
        )


def _split_linear(layer: nn.Linear, per_sample: Tensor, per_ray: Tensor, rows: Tensor) -> Tensor:
    """layer(cat([per_sample, per_ray[rows]])) computed as W_s x_s + (W_r x_r)[rows] + b.

    per_sample (M, A), per_ray (R, B), rows (M,) -> (M, out).
    """
    a = per_sample.shape[-1]
    ray_part = F.linear(per_ray.to(per_sample.dtype), layer.weight[:, a:])  # (R, out)
    return F.linear(per_sample, layer.weight[:, :a], layer.bias) + ray_part[rows]
