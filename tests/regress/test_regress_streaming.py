"""Training on a growing synthetic set (lens_core.regress.streaming): the batch run's steps, epochs that take the
views landed so far, a wait before the final share of the steps, and the mixing rule, worked by hand."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
import torch

from lens_core.datasets.toyworld import make_scene
from lens_core.regress import CoordiNetConfig, RegressConfig, TrainConfig, train_regressor
from lens_core.regress.streaming import StreamUpdate, streaming_real_probability, streaming_step_budget

torch.set_num_threads(1)


def tiny_config(**train) -> RegressConfig:
    model = CoordiNetConfig(backbone="mobilenet_v3_small", image_height=32, image_width=48, head_channels=(32,))
    return RegressConfig(model=model, train=TrainConfig(**{"epochs": 4, "batch_size": 4, **train}))


@dataclass
class ScriptedStream:
    """A stream that hands out `script[i]` at its i-th poll (then nothing, still at the last state)."""

    planned_frames: int
    final_share: float
    script: list[StreamUpdate]
    polls: int = 0
    waits: int = 0
    log: list[str] = field(default_factory=list)

    def poll(self) -> StreamUpdate:
        update = self.script[min(self.polls, len(self.script) - 1)]
        if self.polls >= len(self.script):  # nothing new: keep the last version and completeness
            update = StreamUpdate((), update.complete, update.version)
        self.polls += 1
        return update

    def wait(self) -> None:
        self.waits += 1


@pytest.fixture(scope="module")
def scene():
    return make_scene("indoor", n_train=8, n_test=4, width=48, height=32)


def halves(scene):
    """Two synthetic scenes of 4 frames each: the real training frames again (same units)."""
    train = scene.split_scene("train")
    return train.select([0, 1, 2, 3]), train.select([4, 5, 6, 7])


def test_mixing_and_the_streaming_line_by_hand():
    # Requested half synthetic, 150 of 600 views landed: synthetic share 0.5 * 150 / 600 = 0.125 -> real 0.875.
    assert streaming_real_probability(0.5, 150, 600, real=60) == pytest.approx(0.875)
    assert streaming_real_probability(0.5, 0, 600, real=60) == 1.0  # nothing landed: real only
    assert streaming_real_probability(0.5, 600, 600, real=60) == pytest.approx(0.5)  # complete: as requested
    # No requested share: a uniform draw over the complete set, real 60 / (60 + 600) = 1/11; half landed ->
    # 1 - (10/11) * 0.5 = 6/11.
    assert streaming_real_probability(None, 300, 600, real=60) == pytest.approx(6 / 11)
    # 300 steps, final share 0.25: 225 steps may run before the set is complete, scaled by the frames that exist:
    # 60 real + 150 of 600 views -> 225 * 210 / 660 = 71.59; all 600 landed (not yet complete) -> 225.
    assert streaming_step_budget(300, 0.25, real=60, landed=150, planned=600) == pytest.approx(225 * 210 / 660)
    assert streaming_step_budget(300, 0.25, real=60, landed=600, planned=600) == pytest.approx(225)


def test_epochs_take_the_views_that_landed_and_keep_pace_with_them(scene, tmp_path):
    first, second = halves(scene)
    # 8 real + 8 planned synthetic frames, batches of 4: ceil(16 / 4) = 4 steps per epoch, 4 epochs = 16 steps,
    # the batch run's count. Final share 0.25: the budget is 12 * (8 + landed) / 16 steps while views are missing.
    # Epoch 1 (ends at 4) fits the budget of 6 with none landed; with 4 landed the budget is 9: epoch 2 (ends at 8)
    # runs, epoch 3 (ends at 12) waits until the rest lands and the set is complete.
    stream = ScriptedStream(8, 0.25, [
        StreamUpdate((), False, 0),        # before epoch 1: no view yet
        StreamUpdate((first,), False, 1),  # before epoch 2: the first chunk
        StreamUpdate((), False, 1),        # before epoch 3: nothing new -> wait
        StreamUpdate((), False, 1),        # after one wait: nothing -> wait again
        StreamUpdate((second,), True, 2),  # after the second wait: the rest, complete
    ])
    result = train_regressor(scene, [], tiny_config(), tmp_path / "stream", progress=False, stream=stream)
    history = result.history
    assert [r.steps for r in history] == [4, 8, 12, 16]
    assert [r.synthetic_frames for r in history] == [0, 4, 8, 8]
    assert [r.dataset_version for r in history] == [0, 1, 2, 2]
    assert stream.waits == 2 and stream.polls == 6  # 5 scripted, then one more before epoch 4
    assert result.test_errors is not None and not result.stopped

    batch = train_regressor(scene, [first, second], tiny_config(), tmp_path / "batch", progress=False)
    assert [r.steps for r in batch.history] == [4, 8, 12, 16]  # same steps as the streaming run
    assert [r.synthetic_frames for r in batch.history] == [8, 8, 8, 8]
    assert [r.dataset_version for r in batch.history] == [None] * 4


def test_final_share_one_waits_for_the_complete_set_before_any_step(scene, tmp_path):
    first, second = halves(scene)
    stream = ScriptedStream(8, 1.0, [StreamUpdate((first,), False, 1), StreamUpdate((), False, 1),
                                     StreamUpdate((second,), True, 2)])
    result = train_regressor(scene, [], tiny_config(epochs=1), tmp_path, progress=False, stream=stream)
    assert stream.waits == 2  # incomplete after polls 1 and 2
    assert [r.synthetic_frames for r in result.history] == [8]


def test_a_stop_while_waiting_ends_the_run_and_a_bad_share_is_refused(scene, tmp_path):
    stream = ScriptedStream(8, 1.0, [StreamUpdate((), False, 0)])
    result = train_regressor(scene, [], tiny_config(epochs=1), tmp_path / "a", progress=False, stream=stream,
                             should_stop=lambda: stream.waits >= 3)
    assert result.stopped and result.epoch == 0 and stream.waits == 3
    with pytest.raises(ValueError, match=r"stream.final_share: must be in \(0, 1\], got 0"):
        train_regressor(scene, [], tiny_config(), tmp_path / "b", progress=False,
                        stream=ScriptedStream(8, 0.0, [StreamUpdate((), True, 0)]))
