"""The localize route's answers from one model run: batched pose conversion, the JSON it serialises to, and the
422 for a non-finite output (a model that diverged), without a server or a model."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.api.errors import FieldError
from services.api.localizer import Poses
from services.api.routes.regressors import _answers, _Prepared, _Upload
from services.api.schemas.regressors import LocalizedImage


def _prepared(name: str) -> _Prepared:
    return _Prepared(name=name, width=80, height=60, pixels=np.zeros((3, 60, 80), np.float32), warnings=[],
                     seconds=0.001)


def _poses(covariance: np.ndarray) -> Poses:
    half = math.sqrt(0.5)
    return Poses(position=np.array([[1.0, 2.0, 3.0], [-1.0, 0.0, 0.5]]),
                 quaternion=np.array([[1.0, 0.0, 0.0, 0.0], [half, 0.0, 0.0, half]]),  # identity; 90 deg about z
                 covariance=covariance)


def test_answers_convert_each_pose_of_the_batch():
    uploads = [_Upload("a.png", b"", ("body", "images", 0)), _Upload("b.png", b"", ("body", "images", 1))]
    covariance = np.stack([np.eye(6) * 0.01, np.eye(6) * 0.04])  # (2, 6, 6)
    answers = _answers([_prepared("a.png"), _prepared("b.png")], _poses(covariance), 0.002, uploads)
    assert [answer.name for answer in answers] == ["a.png", "b.png"]
    # Identity rotation, centre (1, 2, 3): the matrix is [I | c] over [0 0 0 1].
    assert answers[0].camera_to_world == [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]]
    # 90 degrees about z, w = z = sqrt(1/2): R = [[0, -1, 0], [1, 0, 0], [0, 0, 1]] (Hamilton, column = axis image).
    np.testing.assert_allclose(answers[1].camera_to_world,
                               [[0, -1, 0, -1], [1, 0, 0, 0], [0, 0, 1, 0.5], [0, 0, 0, 1]], atol=1e-12)
    assert answers[1].quaternion_xyzw == pytest.approx((0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)))
    assert answers[1].covariance[2][2] == pytest.approx(0.04)
    # seconds = the image's own 0.001 s of decoding plus its 0.002 s share of the run.
    assert answers[0].seconds == pytest.approx(0.003)
    # Built without validation, the answer still serialises to what a validated model holds.
    for answer in answers:
        rebuilt = LocalizedImage.model_validate_json(answer.model_dump_json())
        assert rebuilt.model_dump(mode="json") == json.loads(answer.model_dump_json())
        assert rebuilt.position == answer.position


def test_a_non_finite_output_is_a_422_naming_that_image():
    uploads = [_Upload("a.png", b"", ("body", "images", 0)), _Upload("b.png", b"", ("body", "images", 1))]
    covariance = np.stack([np.eye(6), np.eye(6)])
    covariance[1, 3, 3] = np.nan  # the second image's rotation variance diverged
    with pytest.raises(FieldError) as caught:
        _answers([_prepared("a.png"), _prepared("b.png")], _poses(covariance), 0.002, uploads)
    assert caught.value.issue.loc == ["body", "images", 1]
    assert caught.value.issue.type == "no_pose"
    assert "b.png" in caught.value.issue.msg
