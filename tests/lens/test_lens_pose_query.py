"""The pose-query file contract (/tmp/pose_query_contract.md) and the appearance plan (LENS sec. 3.4)."""

import json

import numpy as np
import pytest

from lens_core.cameras import Intrinsics, look_at
from lens_core.lens import AppearanceSpec, PoseQuery, PoseQueryError, appearance_plan


def two_view_query() -> PoseQuery:
    poses = np.stack([look_at([0, 0, 1.5], [1, 0, 1.5]), look_at([1, 2, 1.5], [0, 0, 1.5])])
    return PoseQuery(
        scene_name="toy",
        names=("virtual/000000.png", "virtual/000001.png"),
        poses=poses,
        intrinsics=(Intrinsics(160, 120, 100.0, 100.0, 80.0, 60.0),) * 2,
        appearance=(AppearanceSpec((3, 17), (0.3, 0.7)), AppearanceSpec.single(5)),
        metric_scale=1.0,
        seed=7,
    )


def test_round_trip_and_json_layout(tmp_path):
    query = two_view_query()
    path = tmp_path / "poses.json"
    query.save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses.json"]  # JSON only
    data = json.loads(path.read_text())
    assert {k: data[k] for k in ("format", "version", "scene_name", "metric_scale", "seed")} == {
        "format": "lens-pose-query", "version": 1, "scene_name": "toy", "metric_scale": 1.0, "seed": 7}
    frame = data["frames"][0]
    assert sorted(frame) == ["appearance", "c2w", "intrinsics", "name"]
    assert frame["name"] == "virtual/000000.png"
    assert frame["c2w"][3] == [0, 0, 0, 1]
    assert frame["intrinsics"] == {"width": 160, "height": 120, "fx": 100.0, "fy": 100.0, "cx": 80.0, "cy": 60.0}
    assert frame["appearance"] == {"ids": [3, 17], "weights": [0.3, 0.7]}
    assert data["frames"][1]["appearance"] == {"ids": [5], "weights": [1.0]}
    loaded = PoseQuery.load(path)
    assert len(loaded) == 2
    np.testing.assert_array_equal(loaded.poses, query.poses)
    assert loaded.names == query.names and loaded.intrinsics == query.intrinsics
    assert loaded.appearance == query.appearance and (loaded.seed, loaded.metric_scale) == (7, 1.0)


def edited(tmp_path, edit) -> str:
    path = tmp_path / "q.json"
    two_view_query().save(path)
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))
    with pytest.raises(PoseQueryError) as error:
        PoseQuery.load(path)
    return str(error.value)


def test_load_errors_name_the_field_and_frame(tmp_path):
    def shear(data):
        data["frames"][1]["c2w"][0][1] = 0.5

    assert "frames[1].c2w: rotation part is not orthonormal" in edited(tmp_path, shear)

    def bad_weights(data):
        data["frames"][0]["appearance"]["weights"] = [0.3, 0.3]

    assert "frames[0].appearance.weights: must sum to 1" in edited(tmp_path, bad_weights)

    def no_intrinsics(data):
        del data["frames"][1]["intrinsics"]

    assert "frames[1].intrinsics: missing" in edited(tmp_path, no_intrinsics)

    def bad_width(data):
        data["frames"][0]["intrinsics"]["width"] = -3

    assert "frames[0].intrinsics: intrinsics.width: must be a positive integer" in edited(tmp_path, bad_width)

    def wrong_format(data):
        data["format"] = "something-else"

    message = edited(tmp_path, wrong_format)
    assert message.startswith(str(tmp_path / "q.json")) and "format: expected 'lens-pose-query'" in message

    def float_ids(data):
        data["frames"][0]["appearance"]["ids"] = [1.5, 2]

    assert "frames[0].appearance.ids: expected a list of integers" in edited(tmp_path, float_ids)


def test_constructor_validation():
    query = two_view_query()
    with pytest.raises(PoseQueryError, match="names: 1 entries for 2 poses"):
        PoseQuery(query.scene_name, query.names[:1], query.poses, query.intrinsics, query.appearance, 1.0, 0)
    with pytest.raises(PoseQueryError, match="names must be unique"):
        PoseQuery(query.scene_name, ("a.png", "a.png"), query.poses, query.intrinsics, query.appearance, 1.0, 0)
    with pytest.raises(PoseQueryError, match="2 weights for 1 ids"):
        AppearanceSpec((1,), (0.5, 0.5))


def test_appearance_plan_interpolates_two_distinct_training_ids():
    ids = np.array([4, 9, 9, 12, 30])
    plan = appearance_plan(ids, 500, np.random.default_rng(0))
    assert len(plan) == 500
    for spec in plan:
        assert len(spec.ids) == 2 and spec.ids[0] != spec.ids[1] and set(spec.ids) <= {4, 9, 12, 30}
        assert spec.weights[0] + spec.weights[1] == pytest.approx(1.0) and 0 <= spec.weights[0] <= 1
    # w ~ U[0, 1]: the mean of 500 draws is 0.5 +- 3 * sqrt(1/12 / 500) = 0.5 +- 0.039.
    assert abs(np.mean([s.weights[0] for s in plan]) - 0.5) < 0.039
    # Every one of the 4 distinct ids is drawn (each about 2 * 500 / 4 = 250 times).
    assert {i for s in plan for i in s.ids} == {4, 9, 12, 30}
    assert plan == appearance_plan(ids, 500, np.random.default_rng(0))
    assert plan != appearance_plan(ids, 500, np.random.default_rng(1))


def test_appearance_plan_fixed_and_single_ids():
    assert appearance_plan([2, 3], 3, np.random.default_rng(0), fixed_id=3) == (AppearanceSpec.single(3),) * 3
    assert appearance_plan([6, 6, 6], 2, np.random.default_rng(0)) == (AppearanceSpec.single(6),) * 2
    with pytest.raises(PoseQueryError, match="fixed id 5 is not a training appearance id"):
        appearance_plan([2, 3], 3, np.random.default_rng(0), fixed_id=5)
