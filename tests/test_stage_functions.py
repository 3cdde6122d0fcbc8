"""One pipeline, two executors: every stage of the stage graph (lens_core.stage_graph.PIPELINE) has one function
(lens_core.stage_functions.STAGE_FUNCTIONS), and both the embedded executor (lens_core.pipeline) and the farm's
Celery task of that stage call that very function object.

"Calls" is read from the code: the executor's function (or a function nested in it) names the stage function, and
the name resolves, in the executor's module, to the object in STAGE_FUNCTIONS (not a copy or a look-alike)."""

from __future__ import annotations

import types

import lens_core.pipeline as embedded
from lens_core.stage_functions import STAGE_FUNCTIONS
from lens_core.stage_graph import PIPELINE, PIPELINE_STAGES
from services.domain.stages import PIPELINE_STAGES as FARM_PIPELINE_STAGES
from services.domain.stages import STAGE_TASKS, TaskName
from services.domain.vocabulary import Stage
from workers.tasks import lens as lens_tasks
from workers.tasks import nerf as nerf_tasks
from workers.tasks import render as render_tasks
from workers.trainer import tasks as trainer_tasks

EMBEDDED_STAGES = {"nerf_train": embedded.nerf_stage, "poses": embedded.lens_stage, "render": embedded.render_stage,
                   "train_regressor": embedded.regress_stage}
"""The embedded executor's stage of each stage of the graph (its StageRecord wrapper)."""

FARM_TASKS = {"nerf_train": nerf_tasks.nerf_train, "poses": lens_tasks.poses, "render": render_tasks.render_chunk,
              "train_regressor": trainer_tasks.train_regressor}
"""The farm's task that computes each stage (render: each render chunk renders its range of the views)."""


def global_names(code: types.CodeType) -> set[str]:
    """Every global or attribute name read by `code` and by the functions, lambdas and closures nested in it."""
    names = set(code.co_names)
    for constant in code.co_consts:
        if isinstance(constant, types.CodeType):
            names |= global_names(constant)
    return names


def test_every_stage_of_the_graph_has_one_function_of_its_own():
    # 4 stages (nerf_train, poses, render, train_regressor), 4 distinct functions, in the graph's order; the farm's
    # registry walks the same graph.
    assert tuple(STAGE_FUNCTIONS) == PIPELINE_STAGES == tuple(stage.value for stage in FARM_PIPELINE_STAGES)
    assert len(set(STAGE_FUNCTIONS.values())) == len(PIPELINE) == 4
    assert set(EMBEDDED_STAGES) == set(FARM_TASKS) == set(STAGE_FUNCTIONS)


def test_the_embedded_executor_walks_its_stages_in_the_graph_order():
    walk = global_names(embedded._pipeline_stages.__code__)
    assert {"PIPELINE", *(stage.__name__ for stage in EMBEDDED_STAGES.values())} <= walk
    assert [stage.step for stage in PIPELINE] == ["nerf", "lens", "render", "regress"]


def test_both_executors_call_the_same_function_object_for_each_stage():
    for stage, function in STAGE_FUNCTIONS.items():
        task = FARM_TASKS[stage]
        for executor in (EMBEDDED_STAGES[stage], task.run):
            assert function.__name__ in global_names(executor.__code__), (stage, executor)
            assert executor.__globals__[function.__name__] is function, (stage, executor)


def test_the_farm_tasks_are_the_registered_tasks_of_their_stages():
    # The render stage is opened by plan_render, which fans out the render_chunk tasks that render the views.
    expected = {**{stage: STAGE_TASKS[Stage(stage)] for stage in PIPELINE_STAGES}, "render": TaskName.render_chunk}
    assert {stage: task.name for stage, task in FARM_TASKS.items()} == {
        stage: name.value for stage, name in expected.items()}
