"""Safe CoordiNet checkpoints: safetensors weights plus JSON metadata, never a pickle.

Files in the checkpoint folder:
- `regress.safetensors`: the CoordiNet state dict (backbone, head, BatchNorm statistics).
- `regress_optimizer.safetensors` (training runs): the optimiser's moments, for an exact resume.
- `regress.json`: format name and version, the RegressConfig, the pose normalisation, the
  epoch, the optimiser's hyper-parameters, the history and the last evaluation. Written
  last, each file through a temporary name, so a folder with regress.json is complete.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file

from lens_core import checkpoint_files
from lens_core.cameras import SceneNormalization
from lens_core.checkpoint_files import read_metadata_json, write_atomic
from lens_core.regress.config import RegressConfig
from lens_core.regress.errors import RegressError
from lens_core.regress.evaluate import PoseRegressor
from lens_core.regress.model import CoordiNet

FORMAT = "lens-coordinet-checkpoint"
FORMAT_VERSION = 1
METADATA_FILE = "regress.json"
WEIGHTS_FILE = "regress.safetensors"
OPTIMIZER_FILE = "regress_optimizer.safetensors"


@dataclass
class RegressCheckpoint:
    """The metadata of a checkpoint (regress.json), validated."""

    folder: Path
    """The checkpoint folder."""
    config: RegressConfig
    """Network and training configuration."""
    normalization: SceneNormalization
    """Normalisation of the pose targets."""
    epoch: int
    """Epochs completed when it was saved."""
    scene_name: str = ""
    """Name of the real scene it was trained on."""
    real_frames: int = 0
    """Real training frames."""
    synthetic_frames: int = 0
    """Synthetic training frames, all synthetic scenes together."""
    history: list[dict[str, Any]] = field(default_factory=list)
    """One record per epoch (lens_core.regress.train.EpochRecord as a dict)."""
    evaluation: dict[str, Any] | None = None
    """The last evaluation (split, frames, median errors), if any."""
    optimizer_groups: list[dict[str, Any]] | None = None
    """The optimiser's param_groups (hyper-parameters), when its state was saved."""


def save_checkpoint(
    folder: str | Path, regressor: PoseRegressor, config: RegressConfig, epoch: int,
    history: list[dict[str, Any]] | None = None, optimizer: torch.optim.Optimizer | None = None,
    scene_name: str = "", real_frames: int = 0, synthetic_frames: int = 0, evaluation: dict[str, Any] | None = None,
) -> Path:
    """Write the regressor (and the optimiser state, for resume) into `folder`; returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    weights = {name: value.detach().cpu().contiguous() for name, value in regressor.model.state_dict().items()}
    write_atomic(folder / WEIGHTS_FILE, lambda tmp: save_file(weights, str(tmp)))
    groups = None
    if optimizer is not None:
        tensors, groups = _flatten_optimizer(optimizer)
        write_atomic(folder / OPTIMIZER_FILE, lambda tmp: save_file(tensors, str(tmp)))
    metadata = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "config": config.to_dict(),
        "normalization": regressor.normalization.to_dict(),
        "epoch": int(epoch),
        "scene_name": scene_name,
        "real_frames": int(real_frames),
        "synthetic_frames": int(synthetic_frames),
        "history": list(history or []),
        "evaluation": evaluation,
        "optimizer_groups": groups,
    }
    write_atomic(folder / METADATA_FILE, lambda tmp: tmp.write_text(json.dumps(metadata, indent=2)))
    return folder


def checkpoint_folder(path: str | Path) -> Path:
    """The checkpoint folder for `path` (the folder, its regress.json or its regress.safetensors)."""
    return checkpoint_files.checkpoint_folder(path, METADATA_FILE, WEIGHTS_FILE, "CoordiNet", RegressError)


def has_checkpoint(folder: str | Path) -> bool:
    """Whether `folder` holds a complete checkpoint."""
    return (Path(folder) / METADATA_FILE).is_file()


def read_checkpoint(path: str | Path) -> RegressCheckpoint:
    """The validated metadata of the checkpoint at `path`."""
    folder = checkpoint_folder(path)
    meta_path = folder / METADATA_FILE
    data = read_metadata_json(meta_path, FORMAT, FORMAT_VERSION, ("config", "normalization", "epoch"), RegressError)
    try:
        return RegressCheckpoint(
            folder=folder,
            config=RegressConfig.from_dict(data["config"]),
            normalization=SceneNormalization.from_dict(data["normalization"]),
            epoch=int(data["epoch"]),
            scene_name=str(data.get("scene_name", "")),
            real_frames=int(data.get("real_frames", 0)),
            synthetic_frames=int(data.get("synthetic_frames", 0)),
            history=list(data.get("history") or []),
            evaluation=data.get("evaluation"),
            optimizer_groups=data.get("optimizer_groups"),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise RegressError(meta_path, f"invalid metadata: {exc}") from None


def load_regressor(path: str | Path, device: torch.device | str = "cpu") -> PoseRegressor:
    """Rebuild the regressor saved at `path`, in eval mode on `device`."""
    checkpoint = read_checkpoint(path)
    model = CoordiNet(checkpoint.config.model, initial_weights=False)  # every weight comes from the checkpoint
    load_model_weights(model, checkpoint.folder / WEIGHTS_FILE)
    return PoseRegressor(model.to(device).eval(), checkpoint.normalization)


def load_model_weights(model: CoordiNet, path: Path) -> None:
    """Load regress.safetensors into `model`, naming missing, unexpected or mis-shaped tensors."""
    checkpoint_files.load_matching_state(model, checkpoint_files.read_safetensors(path, RegressError), path,
                                         RegressError, "tensors do not match the config", shown=4)


def load_optimizer_state(optimizer: torch.optim.Optimizer, checkpoint: RegressCheckpoint) -> bool:
    """Restore the optimiser saved with `checkpoint`; False when it has none."""
    path = checkpoint.folder / OPTIMIZER_FILE
    if checkpoint.optimizer_groups is None or not path.is_file():
        return False
    tensors = checkpoint_files.read_safetensors(path, RegressError)
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        _, index, name = key.split(".", 2)
        state.setdefault(int(index), {})[name] = value
    try:
        optimizer.load_state_dict({"state": state, "param_groups": checkpoint.optimizer_groups})
    except (KeyError, ValueError) as exc:
        raise RegressError(path, f"optimiser state does not match the model: {exc}") from None
    return True


def _flatten_optimizer(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
    """Optimiser state -> ({"state.<param>.<name>": tensor}, JSON-able param_groups)."""
    state_dict = optimizer.state_dict()
    tensors = {}
    for index, values in state_dict["state"].items():
        for name, value in values.items():
            tensor = value if isinstance(value, torch.Tensor) else torch.tensor(value)
            tensors[f"state.{index}.{name}"] = tensor.detach().cpu().contiguous()
    groups = [{k: list(v) if isinstance(v, tuple) else v for k, v in group.items()}
              for group in state_dict["param_groups"]]
    return tensors, groups


