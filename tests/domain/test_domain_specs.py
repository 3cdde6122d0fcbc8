"""Per-stage specs build the lens_core config the stage runs, and the stage registry maps every stage to its task
and queue."""

from __future__ import annotations

import pytest

from lens_core import stage_graph
from services.domain.specs import JOB_REQUEST, NERF_PRESET_STEPS, PRESET_R_V, NerfSpec, PosesSpec, RegressorSpec
from services.domain.stages import (
    ENTRY_TASKS,
    KIND_STAGES,
    PIPELINE_STAGES,
    STAGE_TASKS,
    TASK_QUEUES,
    Queue,
    TaskName,
    next_stage,
    stages_of,
)
from services.domain.vocabulary import JobKind, Stage


def test_the_nerf_presets_are_the_ones_that_run():
    paper = NerfSpec().to_core()
    # nerf_pl's NeRF-W: D=8, W=256, 64 coarse + 64 fine samples, 300,000 steps; the farm checkpoints at the end.
    assert (paper.preset, paper.field.depth, paper.field.width) == ("paper", 8, 256)
    assert (paper.sampling.coarse_samples, paper.sampling.fine_samples) == (64, 64)
    assert (paper.train.iterations, paper.train.checkpoint_every) == (300_000, 0)
    fast = NerfSpec(preset="fast", steps=1500).to_core()
    # The fast preset: a one-layer 64-wide trunk on a hash grid, marched through an occupancy grid.
    assert (fast.preset, fast.field.depth, fast.field.width, fast.field.position_encoding) == ("fast", 1, 64, "hash")
    assert (fast.sampling.strategy, fast.sampling.march_steps, fast.occupancy.enabled) == ("marching", 256, True)
    assert fast.train.iterations == 1500
    assert NerfSpec(preset="small") == NerfSpec(preset="fast")  # the old farm names, deprecated
    assert NerfSpec(preset="vanilla") == NerfSpec(preset="paper")


def test_a_pose_count_becomes_the_cores_ratio():
    spec = PosesSpec(preset="outdoor", n=30)
    assert spec.to_core(train_count=10).cameras.views_per_image == 3.0  # 30 cameras / 10 training frames
    assert PosesSpec(preset="indoor", ratio=2.5).to_core(train_count=7).cameras.views_per_image == 2.5


def test_the_limits_read_the_cores_preset_values_without_importing_it():
    # The API checks steps and r_v against LENS_MAX_NERF_STEPS / LENS_MAX_R_V from these torch-free copies.
    for name, steps in NERF_PRESET_STEPS.items():
        assert NerfSpec(preset=name).to_core().train.iterations == steps
        assert NerfSpec(preset=name).training_steps == steps
    assert NerfSpec(preset="paper", steps=7).training_steps == 7
    for name in ("outdoor", "indoor"):
        assert PosesSpec(preset=name, n=1).to_core(train_count=1).volume.resolution == PRESET_R_V == 128
    # 12 training frames x 8.25 = 99 cameras; x 0.01 = 0.12, at least one camera.
    assert PosesSpec(preset="indoor", ratio=8.25).view_count(12) == 99
    assert PosesSpec(preset="indoor", ratio=0.01).view_count(12) == 1
    assert PosesSpec(preset="indoor", n=40).view_count(12) == 40


def test_the_regressor_spec_picks_the_preset_by_device():
    spec = RegressorSpec(backbone="mobilenet_v3_small", epochs=3, batch_size=8, synthetic_fraction=0.25, seed=4)
    cpu = spec.to_core(synthetic_frames=10, cuda=False)
    assert (cpu.model.backbone, cpu.train.epochs, cpu.train.batch_size, cpu.train.seed) == ("mobilenet_v3_small",
                                                                                            3, 8, 4)
    assert cpu.train.real_probability == 0.75  # 1 - the synthetic share
    assert spec.to_core(synthetic_frames=0, cuda=False).train.real_probability is None  # real data only


def test_every_stage_has_a_task_and_every_task_a_queue():
    assert set(STAGE_TASKS) == set(Stage)
    assert set(TASK_QUEUES) == set(TaskName)
    assert set(KIND_STAGES) == set(ENTRY_TASKS) == set(JobKind)
    assert ENTRY_TASKS[JobKind.render] == TaskName.plan_render and ENTRY_TASKS[JobKind.pipeline] == TaskName.pipeline
    assert TASK_QUEUES[TaskName.render_chunk] == Queue.gpu and TASK_QUEUES[TaskName.train_regressor] == Queue.train


def test_the_pipeline_walks_its_stages_in_order():
    walked, stage = [], next_stage(JobKind.pipeline, None)
    while stage is not None:
        walked.append(stage)
        stage = next_stage(JobKind.pipeline, stage)
    assert tuple(walked) == PIPELINE_STAGES == ("nerf_train", "poses", "render", "train_regressor")
    assert PIPELINE_STAGES == stage_graph.PIPELINE_STAGES  # the graph the embedded pipeline walks
    assert stages_of(JobKind.render) == (Stage.render,)
    assert next_stage(JobKind.render, Stage.render) is None and next_stage(JobKind.render, None) is None
    with pytest.raises(ValueError, match="stage: poses is not a stage of a render job"):
        next_stage(JobKind.render, Stage.poses)


def test_a_stored_request_parses_by_its_kind():
    request = JOB_REQUEST.validate_python({"kind": "nerf_train", "scene_id": "s", "preset": "small"})
    assert (type(request).__name__, request.preset, request.priority) == ("NerfTrainJob", "fast", 5)
