"""Safe NeRF-W checkpoints: a folder of safetensors weights and JSON metadata, never a pickle.

Layout of a checkpoint folder:
- `checkpoint.json`: format name and version, the NerfConfig, the SceneBounds (normalisation,
  near/far, grid box), the appearance ids (embedding row r belongs to appearance_ids[r]) and
  their count, the training step, and the training bookkeeping when there is any. Written last.
- `model.safetensors`: the NerfW state dict (fields, embeddings, occupancy grid buffers).
- `train_state.safetensors` (optional): Adam moments and the random generator state, for resume.
The model is rebuilt from these files alone. kwea123/nerf_pl Lightning checkpoints are read by
`lens_core.nerf.nerf_pl.import_nerf_pl`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file

from lens_core import checkpoint_files
from lens_core.checkpoint_files import read_metadata_json, write_atomic
from lens_core.nerf.bounds import SceneBounds
from lens_core.nerf.config import NerfConfig
from lens_core.nerf.density_grid import DensityGrid, install_occupancy, stored_density_grid
from lens_core.nerf.model import NerfW

FORMAT = "lens-nerfw-checkpoint"
FORMAT_VERSION = 1
METADATA_FILE = "checkpoint.json"
WEIGHTS_FILE = "model.safetensors"
TRAIN_STATE_FILE = "train_state.safetensors"


class NerfCheckpointError(ValueError):
    """A file or folder is not a readable NeRF-W checkpoint; the message names it and the problem."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


@dataclass
class TrainState:
    """What resuming a run needs beyond the weights."""

    step: int
    """Optimiser steps done."""
    elapsed_s: float
    """Training wall time so far, seconds."""
    tensors: dict[str, torch.Tensor] = field(default_factory=dict)
    """Optimiser moments and generator state, keyed by name (stored in train_state.safetensors)."""
    history: list[dict[str, float]] = field(default_factory=list)
    """Evaluation records so far (step, seconds, psnr_db)."""


@dataclass
class LoadedCheckpoint:
    """A model rebuilt from a checkpoint, with its bounds and bookkeeping."""

    model: NerfW
    """The model, on the requested device, in eval mode."""
    bounds: SceneBounds
    """Normalisation, near/far and grid box."""
    step: int
    """Training step at which it was saved."""
    scene_name: str
    """Scene it was trained on."""
    source: str
    """"lens" for native checkpoints, "nerf_pl" for imported ones."""
    path: Path
    """Where it was read from."""
    density_grid: DensityGrid | None = None
    """The density queried once after training (lens_core.nerf.density_grid); None when the folder has none or
    one from another step."""


def save_checkpoint(
    path: str | Path, model: NerfW, bounds: SceneBounds, scene_name: str = "", train_state: TrainState | None = None,
) -> Path:
    """Write `model` to the folder `path` (created); returns the folder."""
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {name: value.detach().cpu().contiguous() for name, value in model.state_dict().items()}
    write_atomic(folder / WEIGHTS_FILE, lambda tmp: save_file(tensors, str(tmp)))
    if train_state is not None and train_state.tensors:
        state = {name: value.detach().cpu().contiguous() for name, value in train_state.tensors.items()}
        write_atomic(folder / TRAIN_STATE_FILE, lambda tmp: save_file(state, str(tmp)))
    metadata: dict[str, Any] = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "source": "lens",
        "scene_name": scene_name,
        "config": model.config.to_dict(),
        "bounds": bounds.to_dict(),
        "appearance_count": len(model.appearance_ids),
        "appearance_ids": list(model.appearance_ids),
        "step": 0 if train_state is None else train_state.step,
        "train": None if train_state is None else {"elapsed_s": train_state.elapsed_s, "history": train_state.history},
    }
    write_atomic(folder / METADATA_FILE, lambda tmp: tmp.write_text(json.dumps(metadata, indent=2)))
    return folder


def checkpoint_folder(path: str | Path) -> Path:
    """The checkpoint folder for `path` (the folder, or its checkpoint.json / model.safetensors)."""
    hint = " (a kwea123/nerf_pl .ckpt file is read with `import_nerf_pl`)" if Path(path).suffix == ".ckpt" else ""
    return checkpoint_files.checkpoint_folder(path, METADATA_FILE, WEIGHTS_FILE, "LENS NeRF", NerfCheckpointError,
                                              hint)


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The validated checkpoint.json of a checkpoint folder."""
    folder = checkpoint_folder(path)
    return read_metadata_json(folder / METADATA_FILE, FORMAT, FORMAT_VERSION, ("config", "bounds", "appearance_ids"),
                              NerfCheckpointError)


OCCUPANCIES = ("trained", "density_grid")


def load_checkpoint(path: str | Path, device: torch.device | str = "cpu", occupancy: str = "trained"
                    ) -> LoadedCheckpoint:
    """Rebuild the model saved at `path`; NerfCheckpointError when it is not a valid checkpoint.

    occupancy: "trained" renders with the occupancy grid the weights were trained with; "density_grid" installs
    the checkpoint's stored density grid instead (max-pooled: it skips no cell in which any sample was dense), when
    it has one. bench/density_grid.py measured the second 8-31 % slower to render for +0.1-0.2 dB, hence the
    default."""
    if occupancy not in OCCUPANCIES:
        raise ValueError(f"occupancy: must be one of {', '.join(OCCUPANCIES)}, got {occupancy!r}")
    folder = checkpoint_folder(path)
    metadata = read_metadata(folder)
    meta_path = folder / METADATA_FILE
    try:
        config = NerfConfig.from_dict(metadata["config"])
        bounds = SceneBounds.from_dict(metadata["bounds"])
        model = NerfW(config, metadata["appearance_ids"], aabb=bounds.aabb)
    except (KeyError, TypeError, ValueError) as exc:
        raise NerfCheckpointError(meta_path, f"invalid metadata: {exc}") from None
    load_weights(model, folder / WEIGHTS_FILE)
    step = int(metadata.get("step", 0))
    model = model.to(device).eval()
    grid = stored_density_grid(folder, step) if model.occupancy is not None else None
    if grid is not None and occupancy == "density_grid":
        install_occupancy(model, grid)
    return LoadedCheckpoint(
        model=model, bounds=bounds, step=step, scene_name=str(metadata.get("scene_name", "")),
        source=str(metadata.get("source", "lens")), path=folder, density_grid=grid,
    )


def load_weights(model: NerfW, weights_path: Path) -> None:
    """Load a safetensors state dict into `model`, naming missing, unexpected or mis-shaped tensors."""
    checkpoint_files.load_matching_state(model, read_safetensors(weights_path), weights_path, NerfCheckpointError,
                                         "tensors do not match the config")


def read_safetensors(path: Path) -> dict[str, torch.Tensor]:
    """All tensors of a safetensors file (no code runs while reading)."""
    return checkpoint_files.read_safetensors(path, NerfCheckpointError)


def load_train_state(path: str | Path) -> TrainState | None:
    """The saved training state of a checkpoint folder, or None when it has none."""
    folder = checkpoint_folder(path)
    metadata = read_metadata(folder)
    train = metadata.get("train")
    if train is None or not (folder / TRAIN_STATE_FILE).is_file():
        return None
    return TrainState(
        step=int(metadata.get("step", 0)), elapsed_s=float(train.get("elapsed_s", 0.0)),
        tensors=read_safetensors(folder / TRAIN_STATE_FILE), history=list(train.get("history", [])),
    )

