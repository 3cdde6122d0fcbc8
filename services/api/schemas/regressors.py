"""Localize schemas: the poses a job's exported regressor gives for the images sent to it."""

from __future__ import annotations

from pydantic import BaseModel, Field

Vector3 = tuple[float, float, float]
Quaternion = tuple[float, float, float, float]


class RegressorModel(BaseModel):
    """The exported model that answered."""

    key: str = Field(description="Object key of the ONNX model, jobs/{id}/regressor/regressor.onnx.")
    input_width: int = Field(description="Images are resized to this width (bilinear, antialiased), as in training.")
    input_height: int = Field(description="... and to this height.")
    format_version: int
    position_unit: str = Field(description="`m` when the training scene is metric, else `scene unit`.")
    scene_id: str | None = Field(None, description="The scene it was trained on.")
    backbone: str | None = None
    lens_version: str | None = None


class LocalizedImage(BaseModel):
    """One image's camera pose, in the training scene's own frame and metres (OpenCV camera axes)."""

    name: str = Field(description="The file name sent (multipart), or the `name` query parameter (raw body).")
    width: int = Field(description="Width of the image as sent, pixels.")
    height: int = Field(description="Height of the image as sent, pixels.")
    position: Vector3 = Field(description="Camera centre (x, y, z).")
    quaternion_wxyz: Quaternion = Field(description="Camera-to-world rotation, w first, w >= 0.")
    quaternion_xyzw: Quaternion = Field(description="The same rotation, x-y-z-w (ROS / scipy order).")
    camera_to_world: list[list[float]] = Field(description="4x4 camera-to-world matrix.")
    covariance: list[list[float]] = Field(
        description="6x6 covariance in the ROS PoseWithCovariance layout (x, y, z, rot x, rot y, rot z): "
        "translation block in m^2, rotation block in rad^2; symmetric positive-definite."
    )
    seconds: float = Field(description="Time spent on this image: decoding and resizing, plus its share of the "
                           "model run (the batch's run time divided by the images in it).")
    warnings: list[str] = Field(description="Conversions made: resized to another aspect ratio, grayscale to RGB, "
                                "EXIF rotation, opaque alpha dropped.")


class LocalizeResult(BaseModel):
    job_id: str
    model: RegressorModel
    images: list[LocalizedImage] = Field(description="One per image, in the order sent.")
    seconds: float = Field(description="Time the server spent on the request, from the body read to the answer.")
