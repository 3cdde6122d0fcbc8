"""Import kwea123/nerf_pl (branch `nerfw`) NeRF-W Lightning checkpoints.

The file is read with `torch.load(weights_only=True)`: only tensors, containers and, in a
scoped allow-list, `argparse.Namespace` (the `hyper_parameters` entry) are rebuilt; anything
else is refused with NerfCheckpointError, never unpickled. The sizes are read off the tensor
shapes (see /work/shared/nerf_pl_checkpoint_layout.md), the names mapped by
`NERF_PL_FIELD_NAMES`. Embedding row r belongs to COLMAP image id r, so the appearance ids
are 0..N_vocab-1. nerf_pl scales PhotoTourism scenes so that the largest far bound is 5:
pass its `scale_factor` (scene units per NeRF unit) to express LENS distances in scene units.
"""

from __future__ import annotations

import argparse
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from lens_core.cameras import SceneNormalization
from lens_core.nerf.bounds import SceneBounds
from lens_core.nerf.checkpoint import LoadedCheckpoint, NerfCheckpointError
from lens_core.nerf.config import FieldConfig, NerfConfig, SamplingConfig
from lens_core.nerf.model import NerfW

# nerf_pl module name (inside nerf_coarse. / nerf_fine.) -> NerfWField module name.
NERF_PL_FIELD_NAMES = {
    **{f"xyz_encoding_{i + 1}.0": f"trunk.{i}" for i in range(64)},
    "static_sigma.0": "density_head",
    "xyz_encoding_final": "feature_head",
    "dir_encoding.0": "colour_hidden",
    "static_rgb.0": "colour_head",
    **{f"transient_encoding.{2 * i}": f"transient_layers.{i}" for i in range(32)},
    "transient_sigma.0": "transient_density_head",
    "transient_rgb.0": "transient_colour_head",
    "transient_beta.0": "transient_beta_head",
}
NERF_PL_PREFIXES = {"nerf_coarse.": "coarse.", "nerf_fine.": "fine."}
NERF_PL_EMBEDDINGS = {
    "embedding_a.weight": "embedding_appearance.weight",
    "embedding_t.weight": "embedding_transient.weight",
}
DEFAULT_NEAR, DEFAULT_FAR = 0.1, 5.0


def read_lightning_checkpoint(path: str | Path) -> dict[str, Any]:
    """The top-level dict of a Lightning .ckpt, loaded with weights_only=True (no arbitrary unpickling)."""
    path = Path(path)
    if not path.is_file():
        raise NerfCheckpointError(path, "no such file")
    if not zipfile.is_zipfile(path):
        raise NerfCheckpointError(path, "not a PyTorch checkpoint (expected the zip-based torch.save format)")
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise NerfCheckpointError(path, f"refused: loading it would run code outside the weights-only allow-list "
                                        f"({first})") from None
    except (RuntimeError, OSError, EOFError, ValueError, AttributeError, TypeError) as exc:
        raise NerfCheckpointError(path, f"not a readable PyTorch checkpoint: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("state_dict"), dict):
        raise NerfCheckpointError(path, "not a Lightning checkpoint: no 'state_dict' entry")
    return data


def import_nerf_pl(
    path: str | Path, scale_factor: float = 1.0, near: float = DEFAULT_NEAR, far: float = DEFAULT_FAR,
    metric_scale: float | None = None, device: torch.device | str = "cpu",
) -> LoadedCheckpoint:
    """Rebuild a nerf_pl NeRF-W checkpoint as a NerfW model.

    scale_factor: nerf_pl's scene units per NeRF unit (its `scale_factor`; NeRF = scene / s).
    near, far: sampling bounds in NeRF units (nerf_pl's scaled bounds; far 5 by construction).
    """
    path = Path(path)
    data = read_lightning_checkpoint(path)
    hparams = data.get("hyper_parameters")
    state = {k: v for k, v in data["state_dict"].items() if isinstance(v, torch.Tensor)}
    config = infer_config(path, state, hparams if isinstance(hparams, argparse.Namespace) else None)
    rows = state["embedding_a.weight"].shape[0] if "embedding_a.weight" in state else 1
    if "embedding_t.weight" in state:
        rows = max(rows, state["embedding_t.weight"].shape[0])
    model = NerfW(config, range(rows))
    mapped = map_state_dict(path, state)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(mapped))
    if missing:
        raise NerfCheckpointError(
            path, f"state_dict lacks {len(missing)} tensor(s) the model needs, e.g. {missing[:3]}"
        )
    for name, value in mapped.items():
        if name not in expected or value.shape != expected[name].shape:
            want = tuple(expected[name].shape) if name in expected else "nothing"
            raise NerfCheckpointError(
                path, f"{name}: shape {tuple(value.shape)} does not fit the inferred model ({want})"
            )
    model.load_state_dict(mapped)
    if not scale_factor > 0:
        raise NerfCheckpointError(path, f"scale_factor must be positive, got {scale_factor}")
    normalization = SceneNormalization((0.0, 0.0, 0.0), 1.0 / scale_factor, metric_scale)
    box = (-far, -far, -far, far, far, far)
    bounds = SceneBounds(normalization, float(near), float(far), box)
    step = int(data.get("global_step", 0)) if isinstance(data.get("global_step", 0), int) else 0
    return LoadedCheckpoint(model=model.to(device).eval(), bounds=bounds, step=step, scene_name=path.stem,
                            source="nerf_pl", path=path)


def map_state_dict(path: Path, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """nerf_pl parameter names -> NerfW names; unknown keys raise NerfCheckpointError naming them."""
    mapped, unknown = {}, []
    for key, value in state.items():
        target = _map_key(key)
        if target is None:
            unknown.append(key)
        else:
            mapped[target] = value.float()
    if unknown:
        raise NerfCheckpointError(path, f"unexpected nerf_pl key(s) {sorted(unknown)[:5]}")
    return mapped


def _map_key(key: str) -> str | None:
    if key in NERF_PL_EMBEDDINGS:
        return NERF_PL_EMBEDDINGS[key]
    for prefix, target_prefix in NERF_PL_PREFIXES.items():
        if key.startswith(prefix):
            module, _, param = key[len(prefix):].rpartition(".")
            if module in NERF_PL_FIELD_NAMES and param in ("weight", "bias"):
                return f"{target_prefix}{NERF_PL_FIELD_NAMES[module]}.{param}"
    return None


def infer_config(path: Path, state: dict[str, torch.Tensor], hparams: argparse.Namespace | None) -> NerfConfig:
    """Field sizes from the fine model's tensor shapes; sample counts and beta_min from the hparams."""

    def shape(key: str) -> tuple[int, ...]:
        if key not in state:
            raise NerfCheckpointError(path, f"state_dict has no {key!r}; not a nerf_pl NeRF-W checkpoint")
        return tuple(state[key].shape)

    width, position_in = shape("nerf_fine.xyz_encoding_1.0.weight")
    depth = len({m.group(1) for k in state if (m := re.match(r"nerf_fine\.xyz_encoding_(\d+)\.0\.weight$", k))})
    skips = tuple(
        i for i in range(1, depth) if shape(f"nerf_fine.xyz_encoding_{i + 1}.0.weight")[1] == width + position_in
    )
    appearance_dim = shape("embedding_a.weight")[1] if "embedding_a.weight" in state else 0
    transient_dim = shape("embedding_t.weight")[1] if "embedding_t.weight" in state else 0
    colour_width, colour_in = shape("nerf_fine.dir_encoding.0.weight")
    direction_in = colour_in - width - appearance_dim
    transient_width = shape("nerf_fine.transient_encoding.0.weight")[0] if transient_dim else 128
    transient_depth = len([k for k in state if re.match(r"nerf_fine\.transient_encoding\.\d+\.weight$", k)]) or 4
    for name, channels in (("position", position_in), ("direction", direction_in)):
        if channels < 3 or (channels - 3) % 6:
            raise NerfCheckpointError(path, f"{name} encoding has {channels} channels, expected 3 + 6 N")
    beta_min = float(getattr(hparams, "beta_min", 0.03)) if hparams is not None else 0.03
    coarse = int(getattr(hparams, "N_samples", 64)) if hparams is not None else 64
    fine = int(getattr(hparams, "N_importance", 64)) if hparams is not None else 64
    try:
        field = FieldConfig(
            depth=depth, width=width, skips=skips, position_frequencies=(position_in - 3) // 6,
            direction_frequencies=(direction_in - 3) // 6, colour_width=colour_width, transient_depth=transient_depth,
            transient_width=transient_width, appearance_dim=appearance_dim, transient_dim=transient_dim,
            beta_min=beta_min,
        )
        sampling = SamplingConfig(strategy="hierarchical", coarse_samples=coarse, fine_samples=fine)
    except ValueError as exc:
        raise NerfCheckpointError(path, f"cannot build a model from its shapes: {exc}") from None
    return NerfConfig(field=field, sampling=sampling, preset="nerf_pl")
