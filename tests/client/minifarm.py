"""One small real farm shared by the client, CLI and dashboard tests (tests/farm_harness.py's `Farm` with the
options `MINI_FARM`): uvicorn serving the API (SQLite, a local object store, the machine's Redis db 13 under a key
prefix of its own) and one `lens worker` consuming every queue. It is started once per pytest session, on first use,
whichever of tests/client, tests/cli or tests/dashboard asks first (kept in `config.stash`), and stopped at the end
of the session.

`finished_pipeline` runs one micro `pipeline` job through it (upload, NeRF-W, LENS cameras, renders, CoordiNet): the
job the CLI and dashboard tests look at. `idle_farm` (`IDLE_FARM`) is the API alone, with no worker: its jobs stay
queued (for waiting out a timeout and cancelling without a render burning the cores meanwhile).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TESTS / "api"))
sys.path.insert(0, str(TESTS))

from farm_harness import BIN, REPO_ROOT, Farm, FarmOptions, WorkerSpec, micro_pipeline_body  # noqa: E402

from lens_core.datasets.toyworld import toy_world_config  # noqa: E402

TRAIN_FRAMES, TEST_FRAMES = 8, 4
SCENE_SIZE = (32, 24)
VIRTUAL_VIEWS = 8
VIEW_SIZE = (24, 18)
PIPELINE_TIMEOUT_S = 480  # the trainer also exports regressor.onnx (torch.export: 10-100 s on 2 shared cores)
LENS = str(BIN / "lens")

__all__ = ["BIN", "IDLE_FARM", "LENS", "MINI_FARM", "REPO_ROOT", "FinishedJob", "finished_pipeline", "idle_farm",
           "mini_farm", "micro_scene"]


MINI_FARM = FarmOptions(workers=(WorkerSpec("all1", ("worker", "--queues", "gpu,cpu,train")),),
                        worker_env={"LENS_DEPENDENCY_POLL_S": "0.3"})
"""tests/farm_harness.py's farm with the API (SQLite, a local store, Redis db 13 under its own key prefix) and one
worker on every queue; `farm.client()` makes an authorised `LensClient`."""
IDLE_FARM = FarmOptions(scene=toy_world_config("indoor", n_train=2, n_test=1, width=8, height=6))
"""The API with nobody consuming its queues, and a scene (`farm.scene_id`) whose validation never runs (pending);
`farm.queued_job()` is a nerf_train job that stays queued."""


_FARM = pytest.StashKey["Farm"]()
_IDLE = pytest.StashKey["Farm"]()
_SCENE = pytest.StashKey["str"]()
_PIPELINE = pytest.StashKey["FinishedJob"]()


def _session_farm(request: pytest.FixtureRequest, key: pytest.StashKey, tmp_path_factory: pytest.TempPathFactory,
                  name: str, options: FarmOptions) -> Farm:
    """The farm kept under `key` in the session's stash, started in a temporary folder `name` on first use and
    stopped at the end of the session."""
    stash = request.config.stash
    if key not in stash:
        farm = Farm(tmp_path_factory.mktemp(name), options)
        request.config.add_cleanup(farm.stop)
        stash[key] = farm
    return stash[key]


def mini_farm(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Farm:
    """The session's `MINI_FARM`, started on first use."""
    return _session_farm(request, _FARM, tmp_path_factory, "minifarm", MINI_FARM)


def idle_farm(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Farm:
    """The session's `IDLE_FARM`, started on first use."""
    return _session_farm(request, _IDLE, tmp_path_factory, "idlefarm", IDLE_FARM)


def micro_scene(request: pytest.FixtureRequest, farm: Farm, tmp_path_factory: pytest.TempPathFactory) -> str:
    """A validated outdoor toy world of 8 train + 4 test frames at 32x24, uploaded once as a folder."""
    stash = request.config.stash
    if _SCENE not in stash:
        from lens_core.datasets.toyworld import make_scene, write_scene

        folder = tmp_path_factory.mktemp("micro-toyworld") / "micro-toyworld"
        write_scene(make_scene("outdoor", n_train=TRAIN_FRAMES, n_test=TEST_FRAMES, width=SCENE_SIZE[0],
                               height=SCENE_SIZE[1]), folder, progress=False)
        with farm.client() as client:
            scene = client.wait_for_scene(client.upload_scene(folder).id, timeout=60, poll=0.1)
        assert scene.validation.status == "valid", scene
        stash[_SCENE] = scene.id
    return stash[_SCENE]


def pipeline_body(scene_id: str) -> dict:
    """A micro pipeline: 1 NeRF-W step (small preset), 8 virtual cameras on an r_v = 8 density grid, 24x18
    renders in chunks of 2, one epoch of a MobileNet CoordiNet."""
    return micro_pipeline_body(scene_id, nerf_steps=1, views=VIRTUAL_VIEWS, size=VIEW_SIZE, chunk_size=2)


@dataclass(frozen=True)
class FinishedJob:
    id: str
    scene_id: str
    wall_s: float
    events: tuple[dict, ...] = ()
    """Every event `wait_for_job` received while the job ran (GET /v1/jobs/{id}/events)."""


def finished_pipeline(request: pytest.FixtureRequest, farm: Farm, scene_id: str) -> FinishedJob:
    """The micro pipeline job, run once per session through the real worker, succeeded."""
    stash = request.config.stash
    if _PIPELINE not in stash:
        started = time.monotonic()
        events: list[dict] = []
        with farm.client() as client:
            job = client.create_job(pipeline_body(scene_id))
            # wait_for_job follows the job's event stream (it polls only where the stream is unavailable).
            job = client.wait_for_job(job.id, timeout=PIPELINE_TIMEOUT_S, poll=0.2, on_event=events.append)
        assert job.state == "succeeded", f"{job}\n{farm.logs()}"
        stash[_PIPELINE] = FinishedJob(job.id, scene_id, time.monotonic() - started, tuple(events))
    return stash[_PIPELINE]


# ---- the fixtures tests/client, tests/cli and tests/dashboard import into their conftest.py ----------------------
@pytest.fixture(scope="session")
def farm(request, tmp_path_factory) -> Farm:
    return mini_farm(request, tmp_path_factory)


@pytest.fixture(scope="session")
def idle(request, tmp_path_factory) -> Farm:
    return idle_farm(request, tmp_path_factory)


@pytest.fixture(scope="session")
def scene_id(request, farm, tmp_path_factory) -> str:
    return micro_scene(request, farm, tmp_path_factory)


@pytest.fixture(scope="session")
def pipeline_job(request, farm, scene_id) -> FinishedJob:
    return finished_pipeline(request, farm, scene_id)
