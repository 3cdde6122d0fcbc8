"""Nothing a user sends is ever unpickled. The source is scanned for every way Python code can unpickle, and
hostile pickles (files that would create a marker file if unpickled) go through the real loaders: scene arrays
through an upload and the validation worker, a torch checkpoint through the nerf_pl importer and the CoordiNet
backbone loader."""

from __future__ import annotations

import ast
import io
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest
from farm_servers import REPO_ROOT

SOURCE_FOLDERS = ("lens_core", "services", "workers", "lens_client", "lens_pictures", "bench")
UNPICKLERS = {"pickle.load", "pickle.loads", "pickle.Unpickler", "cPickle.load", "cPickle.loads", "dill.load",
              "dill.loads", "cloudpickle.load", "cloudpickle.loads", "joblib.load", "shelve.open", "marshal.load",
              "marshal.loads", "pandas.read_pickle", "pd.read_pickle", "torch.jit.load", "jsonpickle.decode"}
"""Calls that run code from the data they read."""


def python_files() -> list[Path]:
    return [path for folder in SOURCE_FOLDERS if (REPO_ROOT / folder).is_dir()
            for path in sorted((REPO_ROOT / folder).rglob("*.py"))]


def keyword(call: ast.Call, name: str):
    return next((kw.value for kw in call.keywords if kw.arg == name), None)


def unsafe_calls(tree: ast.AST) -> list[str]:
    """Unpickling calls in a module: the UNPICKLERS, `torch.load` without `weights_only=True`, `np.load` without
    `allow_pickle=False`, and `yaml.load` / `yaml.unsafe_load` (use yaml.safe_load)."""
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        name = ast.unparse(node.func)
        if name in UNPICKLERS or name in ("yaml.load", "yaml.unsafe_load", "yaml.full_load"):
            found.append(name)
        elif name == "torch.load":
            weights_only = keyword(node, "weights_only")
            if not (isinstance(weights_only, ast.Constant) and weights_only.value is True):
                found.append("torch.load without weights_only=True")
        elif name in ("np.load", "numpy.load"):
            allow = keyword(node, "allow_pickle")
            if not (isinstance(allow, ast.Constant) and allow.value is False):
                found.append(f"{name} without allow_pickle=False")
    return found


def test_the_scanner_finds_every_kind_of_unpickling():
    code = """
import pickle, torch, numpy as np, yaml
pickle.loads(b)
torch.load(path)
torch.load(path, weights_only=False)
np.load(path)
np.load(path, allow_pickle=True)
yaml.load(text)
torch.load(path, weights_only=True)
np.load(path, allow_pickle=False)
"""
    assert unsafe_calls(ast.parse(code)) == [
        "pickle.loads", "torch.load without weights_only=True", "torch.load without weights_only=True",
        "np.load without allow_pickle=False", "np.load without allow_pickle=False", "yaml.load"]


def test_no_source_file_unpickles():
    files = python_files()
    assert len(files) > 50  # the scan really covers the project
    problems = {str(path.relative_to(REPO_ROOT)): calls for path in files
                if (calls := unsafe_calls(ast.parse(path.read_text(encoding="utf-8"))))}
    assert problems == {}


class Trap:
    """Unpickling this creates the file `path`: what a hostile pickle would do instead (run any command)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (os.makedirs, (self.path,))


def hostile_npy(marker: Path) -> bytes:
    """An .npy file holding a pickled object array."""
    buffer = io.BytesIO()
    array = np.empty(2, dtype=object)
    array[0], array[1] = Trap(marker), Trap(marker)
    np.save(buffer, array, allow_pickle=True)
    return buffer.getvalue()


def hostile_scenes(marker: Path) -> dict[str, dict[str, bytes]]:
    """Scene archives whose arrays are pickles: an LLFF poses_bounds.npy and a tiny-NeRF .npz."""
    npz = io.BytesIO()
    with zipfile.ZipFile(npz, "w") as archive:  # an .npz is a zip of .npy files
        for name in ("images.npy", "poses.npy", "focal.npy"):
            archive.writestr(name, hostile_npy(marker))
    return {
        "llff": {"fern/poses_bounds.npy": hostile_npy(marker)},
        "tiny_nerf": {"data/tiny_nerf_data.npz": npz.getvalue()},
    }


def test_pickled_scene_arrays_are_refused_unopened(secure_api, tmp_path):
    # The arrays' headers say dtype object (a pickle): the upload is refused from the header, before anything
    # loads the data, and a worker extracting such an archive refuses it the same way.
    from scene_archives import zip_bytes

    from lens_core.datasets import load_scene
    from services.archives import UnsafeArchiveError, safe_extract

    marker = tmp_path / "unpickled"
    before = secure_api.client.get("/v1/scenes").json()["total"]
    for kind, files in hostile_scenes(marker).items():
        archive = zip_bytes(files)
        response = secure_api.client.post("/v1/scenes", files={"archive": (f"{kind}.zip", archive)})
        assert response.status_code == 422, (kind, response.text)
        error = response.json()["error"]
        member = next(iter(files))
        assert error["code"] == "unsafe_archive" and error["field"] == "archive", error
        assert error["message"].startswith(member) and "pickle" in error["message"], error
        with pytest.raises(UnsafeArchiveError, match="pickle"):
            safe_extract(io.BytesIO(archive), tmp_path / kind)
        folder = tmp_path / f"{kind}-files"  # the readers themselves, on the files as they are
        for name, data in files.items():
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            (folder / name).write_bytes(data)
        with pytest.raises(Exception, match="allow_pickle=False|pickle"):
            load_scene(folder / next(iter(files)).split("/")[0])
    assert secure_api.client.get("/v1/scenes").json()["total"] == before
    assert not marker.exists()


def hostile_torch_file(path: Path, marker: Path) -> Path:
    """A torch checkpoint (zip of pickles) whose unpickling would create `marker`."""
    import torch

    torch.save({"state_dict": {"weight": Trap(marker)}}, path)
    return path


def test_hostile_torch_checkpoints_are_refused_unopened(tmp_path):
    from lens_core.nerf.checkpoint import NerfCheckpointError
    from lens_core.nerf.nerf_pl import read_lightning_checkpoint
    from lens_core.regress.errors import RegressError
    from lens_core.regress.model import read_weights_file

    marker = tmp_path / "unpickled"
    with pytest.raises(NerfCheckpointError, match="refused: loading it would run code outside the weights-only"):
        read_lightning_checkpoint(hostile_torch_file(tmp_path / "nerf_pl.ckpt", marker))
    with pytest.raises(RegressError, match="not a readable weights file"):
        read_weights_file(hostile_torch_file(tmp_path / "backbone.pth", marker))
    assert not marker.exists()
