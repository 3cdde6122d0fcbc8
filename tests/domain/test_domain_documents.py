"""The documents stages hand each other: the same JSON as before plus `version`, and files written before
documents carried a version still load (as version 1)."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from services.domain.documents import ChunkReport, DatasetManifest, RegressorMetrics

# A chunk report as `lens.render_chunk` wrote it before documents had a version.
CHUNK_REPORT_V1 = {
    "job_id": "j", "index": 2, "worker": "w1@host", "attempt": 1, "first_pose": 8, "pose_count": 4, "rendered": 3,
    "skipped": 1, "sent_at": 100.0, "task_started_at": 100.5, "began_at": 100.6, "views_done_at": 104.6,
    "load_s": 0.25, "render_s": 3.5, "store_s": 0.125, "bookkeeping_s": 0.0625,
}

# metrics.json of a regressor with two test frames (errors 0.1 m and 0.3 m: median 0.2 m).
METRICS_V1 = {
    "job_id": "j", "scene_id": "s", "split": "test", "metric": True, "real_frames": 16, "synthetic_frames": 32,
    "synthetic_datasets": ["jobs/r/dataset.json"], "backbone": "mobilenet_v3_small", "image_size": [60, 80],
    "epochs": 2, "train_seconds": 3.0, "history": [{"epoch": 1, "loss": 1.5}, {"epoch": 2, "loss": 1.25}],
    "frames": 2, "median_translation_m": 0.2, "median_rotation_deg": 2.0, "translation_m": [0.1, 0.3],
    "rotation_deg": [1.0, 3.0],
}

DATASET_V1 = {
    "format": "lens-dataset", "version": 1, "job_id": "r", "scene_name": "toy", "metric_scale": None,
    "synthetic": {"count": 1, "transforms_key": "jobs/r/transforms.json", "cambridge_key": "jobs/r/poses.txt",
                  "render_query_key": "jobs/r/render/query.json",
                  "frames": [{"key": "jobs/r/views/000000.png", "name": "virtual/000000.png",
                              "c2w": [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                                      [0.0, 0.0, 0.0, 1.0]]}]},
    "real": None,
}


@pytest.mark.parametrize("document, v1", [(ChunkReport, CHUNK_REPORT_V1), (RegressorMetrics, METRICS_V1)])
def test_a_file_without_a_version_loads_as_version_1_and_round_trips(document, v1):
    loaded = document.from_json(json.dumps(v1))
    assert loaded.version == 1
    written = json.loads(loaded.to_json())
    assert written == {**v1, "version": 1}  # the same JSON, plus the version
    assert document.from_json(loaded.to_json()) == loaded


def test_the_dataset_manifest_reads_from_a_manifest_and_writes_the_same_metadata():
    manifest = {"version": 1, "written_at": "2026-12-17T00:00:00+00:00", "metadata": DATASET_V1, "objects": []}
    dataset = DatasetManifest.from_manifest(manifest)
    assert (dataset.version, dataset.synthetic.count, dataset.synthetic.frames[0].name) == (1, 1,
                                                                                            "virtual/000000.png")
    assert dataset.model_dump(mode="json") == DATASET_V1
    without_version = {key: value for key, value in DATASET_V1.items() if key != "version"}
    assert DatasetManifest.model_validate(without_version).version == 1


def test_metrics_without_test_frames_leave_the_per_frame_lists_out():
    # Before documents: a regressor evaluated on no frames wrote the medians as null and no per-frame lists.
    v1 = {key: value for key, value in METRICS_V1.items() if key not in ("translation_m", "rotation_deg")}
    v1 |= {"frames": 0, "median_translation_m": None, "median_rotation_deg": None}
    assert json.loads(RegressorMetrics.from_json(json.dumps(v1)).to_json()) == {**v1, "version": 1}


def test_a_reader_ignores_what_a_newer_writer_added_and_names_what_is_missing():
    newer = {**CHUNK_REPORT_V1, "version": 2, "gpu": "H100"}
    assert ChunkReport.from_json(json.dumps(newer)).version == 2
    with pytest.raises(ValidationError, match="synthetic"):
        DatasetManifest.from_manifest({"metadata": {"format": "lens-dataset", "job_id": "r", "scene_name": "",
                                                    "metric_scale": None}})
    with pytest.raises(ValidationError, match="format"):
        DatasetManifest.from_manifest({"metadata": {**DATASET_V1, "format": "something-else"}})
