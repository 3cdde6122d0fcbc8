"""The client's stage documents (lens_client/documents.py) read what the farm's domain package
(services/domain/documents.py) writes: every field the client reads is one the domain writes, with the same
value, so the two models cannot drift apart. The tests may import both; the client package itself imports
neither the server nor lens_core."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from lens_client import documents as client
from services.domain import documents as domain


def chunk_report() -> domain.ChunkReport:
    # Chunk 2 of job j: poses 8..11, one already stored by an earlier attempt, so 3 rendered.
    return domain.ChunkReport(
        job_id="j", index=2, worker="gpu1@host-a", attempt=2, first_pose=8, pose_count=4, rendered=3, skipped=1,
        sent_at=100.0, task_started_at=100.5, began_at=100.625, views_done_at=104.75, load_s=0.25, render_s=3.5,
        store_s=0.125, bookkeeping_s=0.0625)


def regressor_metrics(with_errors: bool = True) -> domain.RegressorMetrics:
    # Two test frames with errors 0.1 m / 1 deg and 0.3 m / 3 deg: medians 0.2 m and 2 deg.
    per_frame = {"translation_m": [0.1, 0.3], "rotation_deg": [1.0, 3.0]} if with_errors else {}
    return domain.RegressorMetrics(
        job_id="j", scene_id="s", split="test", metric=True, real_frames=16, synthetic_frames=40,
        synthetic_datasets=["jobs/r/dataset.json"], backbone="mobilenet_v3_small", image_size=[60, 80], epochs=2,
        train_seconds=3.5, history=[{"epoch": 1, "loss": 1.5}, {"epoch": 2, "loss": 1.25}],
        frames=2 if with_errors else 0, median_translation_m=0.2 if with_errors else None,
        median_rotation_deg=2.0 if with_errors else None, **per_frame)


@pytest.mark.parametrize("pair", [(client.ChunkReport, domain.ChunkReport),
                                  (client.RegressorMetrics, domain.RegressorMetrics)], ids=lambda p: p[0].__name__)
def test_the_client_reads_only_fields_the_domain_writes(pair):
    mine, written = pair
    assert set(mine.model_fields) <= set(written.model_fields)
    for name, info in mine.model_fields.items():  # what the client needs, the domain always writes
        assert info.is_required() <= written.model_fields[name].is_required(), name


def test_a_chunk_report_written_by_the_domain_reads_in_the_client():
    written = chunk_report()
    report = client.ChunkReport.from_json(written.to_json())
    assert report.model_dump() == written.model_dump(include=set(client.ChunkReport.model_fields))
    assert (report.version, report.job_id, report.index, report.worker) == (1, "j", 2, "gpu1@host-a")
    assert (report.sent_at, report.task_started_at, report.began_at, report.views_done_at) == (
        100.0, 100.5, 100.625, 104.75)
    assert (report.render_s, report.store_s, report.bookkeeping_s) == (3.5, 0.125, 0.0625)
    assert report.worker_name == "gpu1"
    # bench/farm_scaling.py's claim time: began_at - task_started_at = 100.625 - 100.5 = 0.125 s (exact in binary).
    assert report.began_at - report.task_started_at == 0.125


def test_regressor_metrics_written_by_the_domain_read_in_the_client():
    written = regressor_metrics()
    metrics = client.RegressorMetrics.from_json(written.to_json())
    assert metrics.model_dump() == written.model_dump(include=set(client.RegressorMetrics.model_fields))
    assert (metrics.version, metrics.job_id, metrics.real_frames, metrics.synthetic_frames, metrics.frames) == (
        1, "j", 16, 40, 2)
    assert metrics.translation_m == [0.1, 0.3] and metrics.rotation_deg == [1.0, 3.0]
    assert (metrics.median_translation_m, metrics.median_rotation_deg) == (0.2, 2.0)
    assert metrics.synthetic_ratio == 2.5  # 40 synthetic frames / 16 real ones
    assert metrics.has_test_errors


def test_metrics_without_test_frames_have_no_errors_to_compare():
    written = regressor_metrics(with_errors=False).to_json()
    assert "translation_m" not in json.loads(written)  # the domain leaves the per-frame lists out
    metrics = client.RegressorMetrics.from_json(written)
    assert metrics.translation_m is None and metrics.rotation_deg is None and metrics.frames == 0
    assert not metrics.has_test_errors


def test_real_only_metrics_have_ratio_zero():
    metrics = client.RegressorMetrics.from_json(regressor_metrics().model_copy(update={"synthetic_frames": 0})
                                                .to_json())
    assert metrics.synthetic_ratio == 0.0  # 0 / 16


def test_a_newer_farm_document_still_reads():
    written = {**json.loads(chunk_report().to_json()), "version": 2, "gpu_name": "H100"}
    report = client.ChunkReport.from_json(json.dumps(written))
    assert report.version == 2 and report.index == 2  # the unknown field is ignored


def test_a_broken_document_names_the_field():
    written = {**json.loads(chunk_report().to_json()), "render_s": "slow"}
    with pytest.raises(ValidationError, match="render_s"):
        client.ChunkReport.from_json(json.dumps(written))
    missing = json.loads(regressor_metrics().to_json())
    del missing["real_frames"]
    with pytest.raises(ValidationError, match="real_frames"):
        client.RegressorMetrics.from_json(json.dumps(missing))
