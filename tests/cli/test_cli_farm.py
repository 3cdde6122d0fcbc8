"""`lens farm` as users run it: the real `lens` executable in a subprocess, against the real API (uvicorn) and a
real worker (tests/client/minifarm.py). Help texts are also checked in-process, one command at a time."""

from __future__ import annotations

import json
import subprocess

import pytest
from click.testing import CliRunner
from minifarm import LENS, REPO_ROOT

pytestmark = pytest.mark.slow

TIMEOUT_S = 120


def lens(farm, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """`lens farm ARGS` with LENS_API_URL and LENS_API_KEY set for the mini farm."""
    return subprocess.run([LENS, "farm", *args], cwd=REPO_ROOT, env=env or farm.cli_env(), capture_output=True,
                          text=True, timeout=TIMEOUT_S)


def lens_many(farm, *commands: tuple[str, ...]) -> list[subprocess.CompletedProcess]:
    """Several independent `lens farm` commands at once (each is a second of Python start-up)."""
    processes = [subprocess.Popen([LENS, "farm", *args], cwd=REPO_ROOT, env=farm.cli_env(), text=True,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE) for args in commands]
    results = []
    for args, process in zip(commands, processes, strict=True):
        out, err = process.communicate(timeout=TIMEOUT_S)
        results.append(subprocess.CompletedProcess([LENS, "farm", *args], process.returncode, out, err))
    return results


def ok(result: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert result.returncode == 0, f"{result.args}: exit {result.returncode}\n{result.stdout}\n{result.stderr}"
    return result


def test_help_names_every_command_and_option_and_imports_no_torch(farm):
    # PYTHONPROFILEIMPORTTIME makes Python list every module it imports on stderr: torch must not be one.
    top = ok(lens(farm, "--help", env={**farm.cli_env(), "PYTHONPROFILEIMPORTTIME": "1"}))
    for command in ("submit", "status", "wait", "artifacts", "download", "cancel", "scenes", "compare"):
        assert command in top.stdout
    imported = {line.rsplit("|", 1)[-1].strip() for line in top.stderr.splitlines() if line.startswith("import time")}
    assert "lens_client.client" in imported and "httpx" in imported
    assert not {name for name in imported if name.split(".")[0] in ("torch", "torchvision", "celery", "fastapi")}
    from services.cli import main

    runner = CliRunner()
    cases = {
        ("farm", "submit", "--help"): ["nerf-train", "train-regressor", "pipeline", "scene", "job"],
        ("farm", "submit", "pipeline", "--help"): ["--lens-preset", "--ratio", "--epochs", "--wait", "LENS_API_KEY"],
        ("farm", "submit", "render", "--help"): ["--poses-job", "--poses-file", "--appearance", "--chunk-size"],
        ("farm", "submit", "poses", "--help"): ["--preset", "--param", "--n", "--ratio"],
        ("farm", "submit", "nerf-train", "--help"): ["--scene", "--preset", "--steps", "--set"],
        ("farm", "submit", "train-regressor", "--help"): ["--synthetic", "--backbone", "--synthetic-fraction"],
        ("farm", "submit", "job", "--help"): ["JSON or YAML", "--idempotency-key", "--dry-run"],
        ("farm", "submit", "scene", "--help"): ["s3://", "--wait"],
        ("farm", "wait", "--help"): ["Exit status", "124", "--timeout", "--progress"],
        ("farm", "status", "--help"): ["--state", "--kind", "--json"],
        ("farm", "download", "--help"): ["Range", "--resume", "--out"],
        ("farm", "artifacts", "--help"): ["globs", "--kind"],
        ("farm", "cancel", "--help"): ["409"],
        ("farm", "scenes", "--help"): ["validation"],
        ("farm", "compare", "--help"): ["synthetic ratio", "metrics.json", "--out"],
    }
    for args, needles in cases.items():
        result = runner.invoke(main, list(args), terminal_width=120)
        assert result.exit_code == 0, (args, result.output)
        for needle in needles:
            assert needle in result.output, (args, needle)


def dry_run(*args: str) -> dict:
    """The body `lens farm submit ... --dry-run` would send (in-process: no server is asked)."""
    from services.cli import main

    result = CliRunner().invoke(main, ["farm", "submit", *args, "--dry-run"])
    assert result.exit_code == 0, result.output
    return json.loads(result.output)


def test_flags_build_the_job_bodies_the_api_documents(tmp_path):
    poses = tmp_path / "pose_query.json"
    eye = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 2.0], [0.0, 0.0, 0.0, 1.0]]
    poses.write_text(json.dumps({"frames": [{"name": "virtual/000000.png", "c2w": eye}]}))
    assert dry_run("render", "--checkpoint", "s3://bucket/farm/jobs/j/checkpoint/", "--poses-file", str(poses),
                   "--width", "64", "--height", "48", "--appearance", "fixed", "--embedding", "3") == {
        "kind": "render", "checkpoint": {"uri": "s3://bucket/farm/jobs/j/checkpoint/"}, "poses": [eye],
        "resolution": {"width": 64, "height": 48}, "appearance": {"mode": "fixed", "seed": 0, "embedding": 3}}
    assert dry_run("poses", "--checkpoint", "J", "--param", "grid=3d", "--param", "d_max_m=0.5", "--n", "40",
                   "--priority", "9") == {
        "kind": "poses", "checkpoint": {"job_id": "J"}, "seed": 0, "parameters": {"grid": "3d", "d_max_m": 0.5},
        "n": 40, "priority": 9}
    assert dry_run("pipeline", "--scene", "S", "--nerf-preset", "fast", "--lens-preset", "outdoor", "--ratio",
                   "5", "--width", "320", "--height", "240", "--epochs", "30", "--set", "render.chunk_size=16") == {
        "kind": "pipeline", "scene_id": "S", "nerf": {"preset": "fast"},
        "poses": {"seed": 0, "preset": "outdoor", "ratio": 5.0},
        "render": {"resolution": {"width": 320, "height": 240}, "appearance": {"mode": "interpolate", "seed": 0},
                   "chunk_size": 16},
        "regressor": {"epochs": 30, "seed": 0}}
    assert dry_run("pipeline", "--scene", "S", "--lens-preset", "indoor", "--n", "8", "--width", "40", "--height",
                   "30", "--epochs", "4", "--streaming")["regressor"] == {"epochs": 4, "seed": 0, "mode": "streaming"}
    assert dry_run("train-regressor", "--scene", "S", "--synthetic", "R1", "--synthetic", "file:///d/dataset.json",
                   "--epochs", "2", "--synthetic-fraction", "0.25") == {
        "kind": "train_regressor", "scene_id": "S", "synthetic": [{"job_id": "R1"}, {"uri": "file:///d/dataset.json"}],
        "epochs": 2, "seed": 0, "synthetic_fraction": 0.25}


def test_submit_scene_from_a_folder_and_wait_for_validation(farm, tmp_path):
    from lens_core.datasets.toyworld import make_scene, write_scene

    folder = tmp_path / "tiny-world"
    write_scene(make_scene("indoor", n_train=3, n_test=2, width=16, height=12), folder, progress=False)
    result = ok(lens(farm, "submit", "scene", str(folder), "--name", "cli-world", "--wait"))
    scene_id = result.stdout.strip()
    assert "validation  valid" in result.stderr and "frames      5" in result.stderr
    with farm.client() as client:
        scene = client.get_scene(scene_id)
    assert (scene.name, scene.frames, scene.split_sizes) == ("cli-world", 5, {"train": 3, "test": 2})


def test_submit_render_waits_with_a_progress_bar(farm, pipeline_job):
    result = ok(lens(farm, "submit", "render", "--checkpoint", pipeline_job.id, "--poses-job", pipeline_job.id,
                     "--width", "16", "--height", "12", "--chunk-size", "2", "--appearance", "mean",
                     "--wait", "--progress", "--poll", "0.2"))
    job_id = result.stdout.strip().splitlines()[0]
    # The bar counts the 8 views of the pipeline's 8 virtual cameras and ends full.
    assert "render: 100%" in result.stderr and "8/8" in result.stderr
    assert f"job {job_id} succeeded" in result.stderr
    status = json.loads(ok(lens(farm, "status", job_id, "--json")).stdout)
    assert status["state"] == "succeeded" and status["progress"] == {"done": 8, "total": 8, "fraction": 1.0}
    assert status["request"]["appearance"]["mode"] == "mean" and status["request"]["resolution"]["width"] == 16


def test_submit_a_yaml_body_with_overrides(farm, pipeline_job, tmp_path):
    with farm.client() as client:
        frames = json.loads(client.read_artifact(f"jobs/{pipeline_job.id}/poses.json"))["frames"]
    body = tmp_path / "render.yaml"
    poses = "\n".join(f"  - {json.dumps(frame['c2w'])}" for frame in frames[:2])
    body.write_text(f"kind: render\ncheckpoint:\n  job_id: {pipeline_job.id}\n"
                    f"resolution: {{width: 8, height: 6}}\nposes:\n{poses}\n")
    from services.cli import main

    dry = CliRunner().invoke(main, ["farm", "submit", "job", str(body), "--set", "chunk_size=1", "--dry-run"])
    assert dry.exit_code == 0, dry.output
    body_sent = json.loads(dry.output)
    assert body_sent["chunk_size"] == 1 and len(body_sent["poses"]) == 2
    assert body_sent["resolution"] == {"width": 8, "height": 6} and body_sent["checkpoint"] == {
        "job_id": pipeline_job.id}
    job = json.loads(ok(lens(farm, "submit", "job", str(body), "--set", "chunk_size=1", "--set", "priority=7",
                             "--wait", "--json")).stdout)
    assert job["state"] == "succeeded" and job["priority"] == 7 and job["request"]["chunk_size"] == 1
    assert job["progress"]["total"] == 2


def test_status_artifacts_and_a_resumed_download(farm, pipeline_job, tmp_path):
    job_id = pipeline_job.id
    listing, names = lens_many(farm, ("status", "--kind", "pipeline"), ("artifacts", job_id, "plots/*", "--json"))
    row = next(line for line in ok(listing).stdout.splitlines() if line.startswith(job_id))
    assert row.split()[1:5] == ["pipeline", "succeeded", "train_regressor", "100%"]
    plots = {item["name"] for item in json.loads(ok(names).stdout)}
    assert {"plots/top_down.png", "plots/contact_sheet.png", "plots/error_cdf.png"} <= plots

    out = tmp_path / "run"
    first = json.loads(ok(lens(farm, "download", job_id, "plots/*", "metrics.json", "--out", str(out),
                               "--json")).stdout)
    assert {row["status"] for row in first} == {"downloaded"} and len(first) == len(plots) + 1
    for row in first:
        assert (out / row["name"]).read_bytes() == (farm.storage / "jobs" / job_id / row["name"]).read_bytes()

    # An interrupted download of view 3: half of it on disk as .part. The next run continues it, skips what is
    # already complete, and fetches the rest.
    view = farm.storage / "jobs" / job_id / "views" / "000003.png"
    half = view.stat().st_size // 2
    (out / "views").mkdir()
    (out / "views" / "000003.png.part").write_bytes(view.read_bytes()[:half])
    second = json.loads(ok(lens(farm, "download", job_id, "plots/*", "views/*", "--out", str(out),
                                "--json")).stdout)
    by_name = {row["name"]: row for row in second}
    assert by_name["views/000003.png"]["status"] == "resumed" and by_name["views/000003.png"]["resumed_at"] == half
    assert {by_name[name]["status"] for name in plots} == {"present"}
    assert {by_name[f"views/{i:06d}.png"]["status"] for i in (0, 1, 2, 4, 5, 6, 7)} == {"downloaded"}
    for i in range(8):
        name = f"views/{i:06d}.png"
        assert (out / name).read_bytes() == (farm.storage / "jobs" / job_id / name).read_bytes()
    assert not list(out.rglob("*.part*"))


def test_wait_timeout_cancel_and_exit_statuses(idle):
    # On the API with no worker the job stays queued.
    job_id = idle.queued_job()
    timed_out = lens(idle, "wait", job_id, "--timeout", "0", "--no-progress")
    assert timed_out.returncode == 124 and f"job {job_id} still queued after 0 s" in timed_out.stderr
    cancelled = ok(lens(idle, "cancel", job_id))
    assert cancelled.stdout.strip() == f"job {job_id} cancelled"
    again, waited = lens_many(idle, ("cancel", job_id), ("wait", job_id, "--no-progress"))
    assert again.returncode == 1 and f"409 job_finished: job {job_id} is already cancelled" in again.stderr
    assert waited.returncode == 1 and f"job {job_id} cancelled" in waited.stderr


def _poses(farm, pipeline_job) -> list:
    with farm.client() as client:
        return [f["c2w"] for f in json.loads(client.read_artifact(f"jobs/{pipeline_job.id}/poses.json"))["frames"]]


def test_errors_are_one_readable_message(farm, tmp_path):
    from farm_servers import free_port

    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("kind: [unclosed\n")
    env_bad_key = {**farm.cli_env(), "LENS_API_KEY": "lens_wrong"}
    wrong_key = subprocess.Popen([LENS, "farm", "status"], cwd=REPO_ROOT, env=env_bad_key, text=True,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    unknown_scene, unreachable, yaml_error, missing_poses = lens_many(
        farm,
        ("submit", "nerf-train", "--scene", "no-such-scene"),
        ("status", "--url", f"http://127.0.0.1:{free_port()}"),
        ("submit", "job", str(bad_yaml)),
        ("submit", "render", "--checkpoint", "x", "--width", "8", "--height", "6"),
    )
    _, wrong_key_err = wrong_key.communicate(timeout=TIMEOUT_S)
    assert wrong_key.returncode == 1 and "401 unauthorized: invalid or revoked API key" in wrong_key_err
    assert "lens admin create-key" in wrong_key_err and "Traceback" not in wrong_key_err
    assert unknown_scene.returncode == 1
    assert "422 validation_error: scene_id: no scene with id 'no-such-scene'" in unknown_scene.stderr
    assert unreachable.returncode == 1 and "cannot reach the farm API at http://127.0.0.1:" in unreachable.stderr
    assert yaml_error.returncode == 2 and "not valid JSON or YAML" in yaml_error.stderr
    assert missing_poses.returncode == 2 and "give exactly one of --poses-job or --poses-file" in missing_poses.stderr
    for result in (unknown_scene, unreachable, yaml_error, missing_poses):
        assert "Traceback" not in result.stderr


def test_compare_draws_error_against_the_synthetic_ratio(farm, pipeline_job, tmp_path):
    # A CoordiNet on the 8 real frames only (ratio 0) beside the pipeline's, trained on 8 real + 8 LENS views
    # (ratio 8 / 8 = 1).
    real_only = ok(lens(farm, "submit", "train-regressor", "--scene", pipeline_job.scene_id, "--epochs", "1",
                        "--backbone", "mobilenet_v3_small", "--batch-size", "8", "--wait"))
    real_id = real_only.stdout.split()[0]
    out = tmp_path / "compare"
    rows = json.loads(ok(lens(farm, "compare", real_id, pipeline_job.id, "--out", str(out), "--json")).stdout)
    with farm.client() as client:
        metrics = {job: json.loads(client.read_artifact(f"jobs/{job}/metrics.json"))
                   for job in (real_id, pipeline_job.id)}
    assert [(row["label"], row["ratio"], row["frames"]) for row in rows] == [(real_id, 0.0, 4),
                                                                             (pipeline_job.id, 1.0, 4)]
    for row in rows:
        assert row["median_translation_m"] == pytest.approx(metrics[row["label"]]["median_translation_m"])
        assert row["median_rotation_deg"] == pytest.approx(metrics[row["label"]]["median_rotation_deg"])
    assert (out / "error_vs_ratio.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "error_vs_ratio.json").read_text()) == rows
