"""Write a scene to a folder: PNG images plus a nerfstudio transforms.json that load_scene reads back."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from lens_core.datasets.scene import Scene


def write_scene(scene: Scene, folder: str | Path, progress: bool | None = None) -> Path:
    """Render / load every frame of `scene` into `folder`/<image name> as 8-bit PNG, then transforms.json.

    Returns the path of transforms.json. Image names must be relative paths inside the folder.
    """
    from lens_core.datasets.nerfstudio import write_transforms_json

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    disable = not sys.stderr.isatty() if progress is None else not progress
    for i in tqdm(range(len(scene)), desc=f"write {scene.name}", unit="image", disable=disable):
        name = Path(scene.image_names[i])
        if name.is_absolute() or ".." in name.parts:
            raise ValueError(f"write_scene: image_names[{i}] = {str(name)!r} must be a relative path inside the folder")
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        pixels = np.round(np.clip(scene.image(i), 0.0, 1.0) * 255.0).astype(np.uint8)
        Image.fromarray(pixels).save(path)
    path = folder / "transforms.json"
    write_transforms_json(
        path,
        scene.image_names,
        scene.poses,
        scene.intrinsics,
        split=scene.split,
        appearance_ids=scene.appearance_ids,
        metric_scale=scene.metric_scale,
    )
    return path
