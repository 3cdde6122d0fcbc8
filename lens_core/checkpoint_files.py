"""The files of every LENS checkpoint (NeRF-W, CoordiNet): a folder holding JSON metadata beside safetensors, each
file written atomically. Each checkpoint kind passes its file names and its own error type.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

CheckpointError = Callable[[Path, str], Exception]
"""Builds the exception for (path, problem), so every checkpoint kind keeps its own error type."""


def checkpoint_folder(path: str | Path, metadata_file: str, weights_file: str, kind: str, error: CheckpointError,
                      hint: str = "") -> Path:
    """The checkpoint folder for `path` (the folder, or its metadata or weights file); `error` names the path when
    it is missing or is not a folder with both files (`kind`, e.g. "CoordiNet", and `hint` go into the message)."""
    path = Path(path)
    if path.is_file() and path.name in (metadata_file, weights_file):
        path = path.parent
    if not path.exists():
        raise error(path, "no such file or folder")
    if not path.is_dir() or not (path / metadata_file).is_file():
        raise error(path, f"not a {kind} checkpoint: expected a folder with {metadata_file} and {weights_file}{hint}")
    return path


def write_atomic(target: Path, write: Callable[[Path], object]) -> None:
    """`write(temporary path)`, then rename it to `target`: a reader sees the old file or the new one, never half."""
    tmp = target.with_name(target.name + ".tmp")
    write(tmp)
    os.replace(tmp, target)


def read_safetensors(path: Path, error: CheckpointError) -> dict[str, torch.Tensor]:
    """All tensors of a safetensors file (no code runs while reading); `error` names a missing or unreadable file."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if not path.is_file():
        raise error(path, "file missing")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise error(path, f"not a readable safetensors file: {exc}") from None


def read_metadata_json(
    meta_path: Path, format_name: str, version: int, required: Sequence[str], error: CheckpointError,
) -> dict[str, Any]:
    """The JSON object at `meta_path`, checked for its format name, version and required keys.

    `error(path, problem)` builds the exception raised for each problem, so every checkpoint
    kind keeps its own error type.
    """
    try:
        metadata = json.loads(meta_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(meta_path, f"not valid JSON: {exc}") from None
    if not isinstance(metadata, dict) or metadata.get("format") != format_name:
        raise error(meta_path, f"format: expected {format_name!r}")
    if metadata.get("version") != version:
        raise error(meta_path, f"version: expected {version}, got {metadata.get('version')!r}")
    for key in required:
        if key not in metadata:
            raise error(meta_path, f"missing key {key!r}")
    return metadata


def load_matching_state(module: torch.nn.Module, tensors: dict[str, torch.Tensor], path: Path, error: CheckpointError,
                        mismatch: str, shown: int = 5) -> None:
    """Load `tensors` into `module` once their names and shapes match its state dict; otherwise `error` names the
    path and `mismatch` (e.g. "tensors do not match the config") with the first `shown` missing and unexpected
    names, or the first tensor of another shape."""
    expected = module.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise error(path, f"{mismatch}: missing {missing[:shown]}, unexpected {unexpected[:shown]}")
    for name, value in tensors.items():
        if value.shape != expected[name].shape:
            raise error(path, f"{name}: shape {tuple(value.shape)} does not match {tuple(expected[name].shape)}")
    module.load_state_dict(tensors)
