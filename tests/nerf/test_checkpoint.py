"""Checkpoints: safetensors + JSON round trip, resume, and refusal of anything that needs unpickling."""

import json
import pickle
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from lens_core.cameras import Intrinsics
from lens_core.nerf.checkpoint import NerfCheckpointError, load_checkpoint, save_checkpoint
from lens_core.nerf.nerf_pl import import_nerf_pl
from lens_core.nerf.train import Trainer
from lens_core.nerf.view_renderer import NerfRenderer


class CreatesFileWhenUnpickled:
    """Unpickling an instance calls open(marker, "w"), creating the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("encoding", ["frequency", "hash"])
def test_save_load_round_trip_renders_identically(tmp_path, sphere_scene, tiny_config, encoding):
    trainer = Trainer(sphere_scene, tiny_config("marching", encoding=encoding), device="cpu", progress=False)
    trainer.train_step()
    folder = save_checkpoint(tmp_path / "ck", trainer.model, trainer.bounds, sphere_scene.name)
    metadata = json.loads((folder / "checkpoint.json").read_text())
    assert metadata["format"] == "lens-nerfw-checkpoint" and metadata["version"] == 1
    assert metadata["appearance_count"] == 5 and metadata["appearance_ids"] == [10, 11, 12, 13, 14]
    assert metadata["bounds"]["normalization"]["scale"] == trainer.bounds.normalization.scale
    loaded = load_checkpoint(folder)
    camera = Intrinsics.from_fov(6, 5, 50.0)
    before = NerfRenderer(trainer.model, trainer.bounds, device="cpu").render_view(sphere_scene.poses[1], camera, 12)
    after = NerfRenderer(loaded.model, loaded.bounds, device="cpu").render_view(sphere_scene.poses[1], camera, 12)
    assert np.array_equal(before.rgb, after.rgb) and np.array_equal(before.depth, after.depth)
    assert torch.equal(loaded.model.occupancy.occupancy, trainer.model.occupancy.occupancy)


def test_resume_continues_exactly(tmp_path, sphere_scene, tiny_config):
    # lr == lr_final in the tiny config, so the schedule does not depend on the total iterations.
    straight = Trainer(sphere_scene, tiny_config("marching", iterations=6), device="cpu", progress=False)
    straight.fit()
    first = Trainer(sphere_scene, tiny_config("marching", iterations=3), out=tmp_path / "run", device="cpu",
                    progress=False)
    first.fit()
    resumed = Trainer.resume(tmp_path / "run", sphere_scene, tiny_config("marching", iterations=6), progress=False)
    assert resumed.step == 3
    resumed.fit()
    for name, value in straight.model.state_dict().items():
        assert torch.equal(value, resumed.model.state_dict()[name]), name
    with pytest.raises(NerfCheckpointError, match="only the train section"):
        Trainer.resume(tmp_path / "run", sphere_scene, tiny_config("hierarchical"), progress=False)


def test_resume_takes_a_generator_saved_on_another_device_kind(tmp_path, sphere_scene, tiny_config):
    # A CUDA trainer saves its Philox generator state (16 bytes: seed and offset); a CPU one cannot set_state it
    # (it expects 5056 bytes). The run must resume anyway, from a generator seeded by (seed, step), and say so.
    first = Trainer(sphere_scene, tiny_config("marching", iterations=2), out=tmp_path / "run", device="cpu",
                    progress=False)
    first.fit()
    state_file = tmp_path / "run" / "train_state.safetensors"
    state = load_file(state_file)
    state["generator"] = torch.zeros(16, dtype=torch.uint8)
    save_file(state, state_file)
    messages = []
    resumed = Trainer.resume(tmp_path / "run", sphere_scene, tiny_config("marching", iterations=4), progress=False,
                             log=messages.append)
    assert resumed.step == 2
    assert len(messages) == 1 and "saved on another kind of device" in messages[0]
    again = Trainer.resume(tmp_path / "run", sphere_scene, tiny_config("marching", iterations=4), progress=False)
    assert torch.equal(resumed.generator.get_state(), again.generator.get_state())  # the same seed each time
    assert resumed.fit().steps == 4


def test_not_a_checkpoint_is_a_clear_error(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(NerfCheckpointError, match="notes.txt: not a LENS NeRF checkpoint"):
        load_checkpoint(text)
    with pytest.raises(NerfCheckpointError, match="missing.ckpt: no such file"):
        load_checkpoint(tmp_path / "missing.ckpt")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "checkpoint.json").write_text("{not json")
    with pytest.raises(NerfCheckpointError, match="checkpoint.json: not valid JSON"):
        load_checkpoint(broken)
    (broken / "checkpoint.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(NerfCheckpointError, match="format: expected 'lens-nerfw-checkpoint'"):
        load_checkpoint(broken)
    with pytest.raises(NerfCheckpointError, match="notes.txt: not a PyTorch checkpoint"):
        import_nerf_pl(text)


def test_mismatched_weights_are_named(tmp_path, sphere_scene, tiny_config):
    trainer = Trainer(sphere_scene, tiny_config(), device="cpu", progress=False)
    folder = save_checkpoint(tmp_path / "ck", trainer.model, trainer.bounds)
    metadata = json.loads((folder / "checkpoint.json").read_text())
    metadata["config"]["field"]["width"] = 32
    (folder / "checkpoint.json").write_text(json.dumps(metadata))
    # Saved with width 16: the coarse colour layer reads 16 + 15 (2 direction frequencies) = 31 inputs,
    # the edited config expects 32 + 15 = 47. The first such tensor in name order is named.
    with pytest.raises(NerfCheckpointError, match=r"model.safetensors: coarse.colour_hidden.weight: shape \(8, 31\) "
                                                  r"does not match \(8, 47\)"):
        load_checkpoint(folder)


def test_malicious_pickle_is_refused_and_never_runs(tmp_path):
    live_marker = tmp_path / "proof_payload_is_live"
    pickle.loads(pickle.dumps(CreatesFileWhenUnpickled(live_marker)))
    assert live_marker.exists()  # the payload really creates a file when unpickled

    marker = tmp_path / "pwned"
    raw = tmp_path / "evil.ckpt"
    raw.write_bytes(pickle.dumps({"state_dict": CreatesFileWhenUnpickled(marker)}))
    zipped = tmp_path / "evil_zip.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": CreatesFileWhenUnpickled(marker)}, zipped)
    disguised = tmp_path / "disguised"
    disguised.mkdir()
    (disguised / "checkpoint.json").write_text(json.dumps({
        "format": "lens-nerfw-checkpoint", "version": 1, "config": {}, "bounds": {
            "normalization": {"centre": [0, 0, 0], "scale": 1.0}, "near": 0.1, "far": 1.0, "aabb": [0, 0, 0, 1, 1, 1]},
        "appearance_ids": [0]}))
    (disguised / "model.safetensors").write_bytes(raw.read_bytes())

    for path in (raw, zipped, disguised):
        with pytest.raises(NerfCheckpointError):
            load_checkpoint(path)
    with pytest.raises(NerfCheckpointError, match="not a PyTorch checkpoint"):
        import_nerf_pl(raw)
    with pytest.raises(NerfCheckpointError, match="refused: loading it would run code"):
        import_nerf_pl(zipped)
    with pytest.raises(NerfCheckpointError, match="model.safetensors: not a readable safetensors file"):
        load_checkpoint(disguised)
    assert not marker.exists()


def test_a_stage_resumes_from_its_last_periodic_checkpoint(tmp_path, sphere_scene, tiny_config):
    """What a farm worker does: copy every periodic checkpoint away (to object storage); the worker is killed; the
    re-sent stage starts from that copy and ends where an uninterrupted run ends."""
    from lens_core.stage_functions import train_nerf_stage

    # The uninterrupted stage (its end installs the density grid it stores, as the resumed one's does).
    straight = train_nerf_stage(sphere_scene, tiny_config("marching", iterations=6), tmp_path / "straight",
                                device="cpu").trainer
    saved = tmp_path / "stored"
    seen = []

    def store(step: int, folder) -> None:
        seen.append(step)
        shutil.copytree(folder, saved, dirs_exist_ok=True)

    def killed_after_step_4() -> bool:
        return len(seen) == 2  # the checkpoints of steps 2 and 4 are stored: the worker dies before step 5

    first = train_nerf_stage(sphere_scene, tiny_config("marching", iterations=6, checkpoint_every=2),
                             tmp_path / "first", device="cpu", should_stop=killed_after_step_4, on_checkpoint=store)
    # Checkpoints every 2 steps of 6: after steps 2 and 4 (the one at the end is the stage's own, not a periodic one).
    assert seen == [2, 4] and first.result.stopped and load_checkpoint(saved).step == 4
    said = []
    resumed = train_nerf_stage(sphere_scene, tiny_config("marching", iterations=6, checkpoint_every=2), saved,
                               device="cpu", log=said.append, resume=True, on_checkpoint=store)
    assert "resumed from step 4 of 6" in said and resumed.result.steps == 6 and not resumed.result.stopped
    assert seen == [2, 4]  # steps 5 and 6 wrote no periodic checkpoint (6 is the end)
    for name, value in straight.model.state_dict().items():  # Adam moments and the generator came back too
        assert torch.equal(value, resumed.trainer.model.state_dict()[name]), name
    fresh = train_nerf_stage(sphere_scene, tiny_config("marching", iterations=2), tmp_path / "empty", device="cpu",
                             log=said.append, resume=True)
    assert fresh.result.steps == 2  # resume with no checkpoint there: a fresh run
