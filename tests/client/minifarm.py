"""One small real farm shared by the client, CLI and dashboard tests: uvicorn serving the API (SQLite, a local
object store, the machine's Redis db 13 under a key prefix of its own) and one `lens worker` consuming every
queue. It is started once per pytest session, on first use, whichever of tests/client, tests/cli or
tests/dashboard asks first (kept in `config.stash`), and stopped at the end of the session.

`finished_pipeline` runs one micro `pipeline` job through it (upload, NeRF-W, LENS cameras, renders, CoordiNet):
the job the CLI and dashboard tests look at. `idle_farm` is the API alone, with no worker: its jobs stay queued
(for waiting out a timeout and cancelling without a render burning the cores meanwhile).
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

from farm_harness import BIN, REPO_ROOT, Harness, WorkerProcess  # noqa: E402
from farm_servers import ApiServer  # noqa: E402

from lens_client import LensClient, RetryPolicy  # noqa: E402

TRAIN_FRAMES, TEST_FRAMES = 8, 4
SCENE_SIZE = (32, 24)
VIRTUAL_VIEWS = 8
VIEW_SIZE = (24, 18)
PIPELINE_TIMEOUT_S = 480  # the trainer also exports regressor.onnx (torch.export: 10-100 s on 2 shared cores)
LENS = str(BIN / "lens")

__all__ = ["BIN", "LENS", "REPO_ROOT", "FinishedJob", "IdleFarm", "MiniFarm", "finished_pipeline", "idle_farm",
           "mini_farm", "micro_scene"]


class MiniFarm(Harness):
    """The API and one worker on all queues; `client()` makes an authorised `LensClient`."""

    def __init__(self, workdir: Path, api_env: dict[str, str] | None = None) -> None:
        super().__init__()
        self.workdir = workdir
        try:
            self.api = ApiServer(workdir, f"sqlite:///{workdir / 'lens.db'}", api_env)
            self.cleanups += [self.api.clear_broker, self.api.stop]
            self.env = {**self.api.env, "LENS_RETRY_DELAY_S": "0.2", "LENS_DEPENDENCY_POLL_S": "0.3",
                        "LENS_HEARTBEAT_INTERVAL_S": "1"}
            self.worker = WorkerProcess(workdir, self.env, "all1", ["worker", "--queues", "gpu,cpu,train"])
            self.worker.start()
            self.cleanups.append(self.worker.stop)
            self.key = self.api.create_key("client-tests")
            self.worker.wait_ready()
        except BaseException:
            self.stop()
            raise

    @property
    def url(self) -> str:
        return self.api.base_url

    @property
    def storage(self) -> Path:
        return self.workdir / "storage"

    def client(self, **kwargs) -> LensClient:
        return LensClient(self.url, self.key, retry=kwargs.pop("retry", RetryPolicy(attempts=3, backoff_s=0.1)),
                          **kwargs)

    def cli_env(self) -> dict[str, str]:
        """Environment for `lens farm` subprocesses: the URL and key through LENS_API_URL / LENS_API_KEY."""
        import os

        return {**os.environ, "LENS_API_URL": self.url, "LENS_API_KEY": self.key, "COLUMNS": "200"}

    def logs(self) -> str:
        return self.worker.log.read_text(errors="replace")[-4000:]


class IdleFarm:
    """The API with nobody consuming its queues, a key, and a scene whose validation never runs (pending)."""

    def __init__(self, workdir: Path, scene_folder: Path) -> None:
        self.api = ApiServer(workdir, f"sqlite:///{workdir / 'lens.db'}")
        try:
            self.key = self.api.create_key("idle-tests")
            with self.client() as client:
                self.scene_id = client.upload_scene(scene_folder).id
        except BaseException:
            self.stop()
            raise

    @property
    def url(self) -> str:
        return self.api.base_url

    def client(self) -> LensClient:
        return LensClient(self.url, self.key, retry=RetryPolicy(attempts=3, backoff_s=0.1))

    def queued_job(self) -> str:
        """A nerf_train job that stays queued."""
        with self.client() as client:
            return client.create_job({"kind": "nerf_train", "scene_id": self.scene_id, "preset": "small"}).id

    def cli_env(self) -> dict[str, str]:
        import os

        return {**os.environ, "LENS_API_URL": self.url, "LENS_API_KEY": self.key}

    def stop(self) -> None:
        self.api.stop()
        self.api.clear_broker()


_FARM = pytest.StashKey["MiniFarm"]()
_IDLE = pytest.StashKey["IdleFarm"]()
_SCENE = pytest.StashKey["str"]()
_PIPELINE = pytest.StashKey["FinishedJob"]()


def mini_farm(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> MiniFarm:
    """The session's MiniFarm, started on first use."""
    stash = request.config.stash
    if _FARM not in stash:
        farm = MiniFarm(tmp_path_factory.mktemp("minifarm"))
        request.config.add_cleanup(farm.stop)
        stash[_FARM] = farm
    return stash[_FARM]


def idle_farm(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> IdleFarm:
    """The session's IdleFarm, started on first use."""
    stash = request.config.stash
    if _IDLE not in stash:
        from lens_core.datasets.toyworld import make_scene, write_scene

        folder = tmp_path_factory.mktemp("idle-scene") / "idle-world"
        write_scene(make_scene("indoor", n_train=2, n_test=1, width=8, height=6), folder, progress=False)
        farm = IdleFarm(tmp_path_factory.mktemp("idlefarm"), folder)
        request.config.add_cleanup(farm.stop)
        stash[_IDLE] = farm
    return stash[_IDLE]


def micro_scene(request: pytest.FixtureRequest, farm: MiniFarm, tmp_path_factory: pytest.TempPathFactory) -> str:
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
    return {
        "kind": "pipeline",
        "scene_id": scene_id,
        "nerf": {"preset": "small", "steps": 1},
        "poses": {
            "parameters": {"grid": "2d", "r_v": 8, "t_sigma": 20.0, "d_max_m": 8.0, "d_sigma_m": 1.0,
                           "e_max_m": 1.0, "theta_deg": 15.0},
            "n": VIRTUAL_VIEWS,
            "seed": 0,
        },
        "render": {"resolution": {"width": VIEW_SIZE[0], "height": VIEW_SIZE[1]}, "chunk_size": 2},
        "regressor": {"backbone": "mobilenet_v3_small", "epochs": 1, "batch_size": 8},
    }


@dataclass(frozen=True)
class FinishedJob:
    id: str
    scene_id: str
    wall_s: float
    events: tuple[dict, ...] = ()
    """Every event `wait_for_job` received while the job ran (GET /v1/jobs/{id}/events)."""


def finished_pipeline(request: pytest.FixtureRequest, farm: MiniFarm, scene_id: str) -> FinishedJob:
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
def farm(request, tmp_path_factory) -> MiniFarm:
    return mini_farm(request, tmp_path_factory)


@pytest.fixture(scope="session")
def idle(request, tmp_path_factory) -> IdleFarm:
    return idle_farm(request, tmp_path_factory)


@pytest.fixture(scope="session")
def scene_id(request, farm, tmp_path_factory) -> str:
    return micro_scene(request, farm, tmp_path_factory)


@pytest.fixture(scope="session")
def pipeline_job(request, farm, scene_id) -> FinishedJob:
    return finished_pipeline(request, farm, scene_id)
