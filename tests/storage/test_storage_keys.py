"""Deterministic object keys and the artifact kinds read back from them."""

from __future__ import annotations

import pytest

from services.storage import InvalidKey
from services.storage.keys import (
    ArtifactKind,
    artifact_kind,
    checkpoint_key,
    chunk_manifest_key,
    dataset_manifest_key,
    dataset_version_key,
    job_manifest_key,
    metrics_key,
    plot_key,
    poses_key,
    regressor_key,
    scene_archive_key,
    scene_manifest_key,
    view_key,
)

JOB = "0b7e2d4c-8f7a-4b1e-9c55-3f1a2b3c4d5e"


def test_keys_are_deterministic():
    assert scene_archive_key("s1", "zip") == "scenes/s1/archive.zip"
    assert scene_manifest_key("s1") == "scenes/s1/manifest.json"
    assert view_key(JOB, 7) == f"jobs/{JOB}/views/000007.png"
    assert view_key(JOB, 1234567) == f"jobs/{JOB}/views/1234567.png"
    assert poses_key(JOB) == f"jobs/{JOB}/poses.json"
    assert job_manifest_key(JOB) == f"jobs/{JOB}/manifest.json"


@pytest.mark.parametrize(
    "key, kind",
    [
        (checkpoint_key(JOB), ArtifactKind.checkpoint),
        (poses_key(JOB), ArtifactKind.poses),
        (view_key(JOB, 3), ArtifactKind.view),
        (dataset_manifest_key(JOB), ArtifactKind.dataset_manifest),
        (regressor_key(JOB), ArtifactKind.regressor),
        (metrics_key(JOB), ArtifactKind.metrics),
        (plot_key(JOB, "cdf.png"), ArtifactKind.plot),
        (job_manifest_key(JOB), ArtifactKind.manifest),
        (f"jobs/{JOB}/notes.txt", ArtifactKind.other),
        ("scenes/s/archive.zip", ArtifactKind.other),
    ],
)
def test_artifact_kind(key, kind):
    assert artifact_kind(key) == kind


@pytest.mark.parametrize("bad", ["", "..", "a/b", "../x", ".x"])
def test_ids_must_be_one_safe_segment(bad):
    with pytest.raises(InvalidKey):
        poses_key(bad)


def test_bad_archive_kind_and_index():
    with pytest.raises(InvalidKey):
        scene_archive_key("s", "rar")
    with pytest.raises(InvalidKey, match="view index -1: must be >= 0"):
        view_key(JOB, -1)
    with pytest.raises(InvalidKey, match="chunk index -2: must be >= 0"):
        chunk_manifest_key(JOB, -2)
    with pytest.raises(InvalidKey, match="dataset version 0: must be >= 1"):
        dataset_version_key(JOB, 0)


def test_a_streaming_dataset_keys():
    assert chunk_manifest_key(JOB, 3) == f"jobs/{JOB}/dataset/chunks/000003.json"
    assert dataset_version_key(JOB, 12) == f"jobs/{JOB}/dataset/versions/000012.json"
    assert artifact_kind(dataset_version_key(JOB, 1)) == ArtifactKind.dataset_manifest
