"""Reading the JSON metadata that every LENS checkpoint (NeRF-W, CoordiNet) carries beside its safetensors."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any


def read_metadata_json(
    meta_path: Path, format_name: str, version: int, required: Sequence[str],
    error: Callable[[Path, str], Exception],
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
