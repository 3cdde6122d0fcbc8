"""Cooperative stopping of NeRF-W training: `should_stop()` is asked before every step and every evaluated view;
the run ends there, reports `stopped`, skips the final evaluation and still writes its checkpoint."""

from lens_core.nerf.checkpoint import load_checkpoint
from lens_core.nerf.train import Trainer, train_nerf


def test_training_stops_before_the_next_step(tmp_path, sphere_scene, tiny_config):
    trainer = Trainer(sphere_scene, tiny_config(iterations=10, checkpoint_every=0), out=tmp_path / "ckpt",
                      device="cpu", progress=False)
    # Asked before steps 1, 2, 3 and 4 (the trainer has done 0, 1, 2 and 3 of them): True once 3 are done.
    result = trainer.fit(should_stop=lambda: trainer.step >= 3)
    assert (result.steps, result.stopped, result.eval) == (3, True, None)
    assert load_checkpoint(tmp_path / "ckpt").step == 3  # a resume continues from step 3


def test_training_stops_during_the_final_evaluation(tmp_path, sphere_scene, tiny_config):
    asked_after_training = []

    def should_stop() -> bool:
        if trainer.step < 2:
            return False
        asked_after_training.append(trainer.step)
        return True

    trainer = Trainer(sphere_scene, tiny_config(iterations=2), device="cpu", progress=False)
    result = trainer.fit(should_stop=should_stop)
    # Both steps ran (asked before each with 0 and 1 done); then asked before the one held-out view: stop.
    assert (result.steps, result.stopped, result.eval) == (2, True, None)
    assert asked_after_training == [2]


def test_a_run_never_asked_to_stop_finishes(tmp_path, sphere_scene, tiny_config):
    result = train_nerf(sphere_scene, tiny_config(iterations=2), tmp_path / "ckpt", device="cpu", progress=False,
                        should_stop=lambda: False)
    assert (result.steps, result.stopped) == (2, False) and result.eval is not None
