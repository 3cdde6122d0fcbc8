"""Pinhole intrinsics with optional OpenCV (Brown-Conrady) distortion."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Distortion:
    """OpenCV radial-tangential distortion coefficients (cv2 order k1, k2, p1, p2, k3)."""

    k1: float = 0.0
    """First radial coefficient."""
    k2: float = 0.0
    """Second radial coefficient."""
    p1: float = 0.0
    """First tangential coefficient."""
    p2: float = 0.0
    """Second tangential coefficient."""
    k3: float = 0.0
    """Third radial coefficient."""

    @property
    def is_zero(self) -> bool:
        return not any((self.k1, self.k2, self.p1, self.p2, self.k3))

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) undistorted normalised image coordinates -> distorted ones."""
        xy = np.asarray(xy, dtype=np.float64)
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        yd = y * radial + self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def undistort(self, xy_distorted: np.ndarray, iterations: int = 20) -> np.ndarray:
        """(..., 2) distorted normalised coordinates -> undistorted, by fixed-point iteration.

        The same scheme as OpenCV's cv::undistortPoints: x <- (x_d - tangential(x)) / radial(x).
        """
        xy_d = np.asarray(xy_distorted, dtype=np.float64)
        x, y = xy_d[..., 0].copy(), xy_d[..., 1].copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
            dx = 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
            dy = self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
            x = (xy_d[..., 0] - dx) / radial
            y = (xy_d[..., 1] - dy) / radial
        return np.stack([x, y], axis=-1)

    def as_tuple(self) -> tuple[float, float, float, float, float]:
        return (self.k1, self.k2, self.p1, self.p2, self.k3)


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera. Pixel (u, v) has its centre at (u + 0.5, v + 0.5)."""

    width: int
    """Image width in pixels."""
    height: int
    """Image height in pixels."""
    fx: float
    """Focal length along x, in pixels."""
    fy: float
    """Focal length along y, in pixels."""
    cx: float
    """Principal point x, in pixels (continuous coordinates: the image spans [0, width])."""
    cy: float
    """Principal point y, in pixels."""
    distortion: Distortion | None = None
    """Optional OpenCV distortion; None means an ideal pinhole."""

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or value <= 0:
                raise ValueError(f"intrinsics.{name}: must be a positive integer, got {value!r}")
        for name in ("fx", "fy", "cx", "cy"):
            value = float(getattr(self, name))
            if not np.isfinite(value):
                raise ValueError(f"intrinsics.{name}: must be finite, got {value!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"intrinsics.fx/fy: focal lengths must be positive, got {self.fx}, {self.fy}")
        if self.distortion is not None and self.distortion.is_zero:
            object.__setattr__(self, "distortion", None)

    @classmethod
    def from_fov(cls, width: int, height: int, fov_x_deg: float) -> Intrinsics:
        """Centred pinhole with square pixels and the given horizontal field of view."""
        f = width / (2 * np.tan(np.radians(fov_x_deg) / 2))
        return cls(width, height, f, f, width / 2, height / 2)

    @property
    def K(self) -> np.ndarray:
        """3x3 calibration matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def resized(self, width: int, height: int) -> Intrinsics:
        """The same camera for an image resampled to width x height."""
        sx, sy = width / self.width, height / self.height
        return dataclasses.replace(
            self, width=width, height=height, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy
        )

    def pixel_centres(self) -> np.ndarray:
        """(H * W, 2) continuous (x, y) coordinates of every pixel centre, row-major."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5, indexing="xy")
        return np.stack([u.ravel(), v.ravel()], axis=-1)

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """(..., 3) points in OpenCV camera coordinates -> (..., 2) pixel coordinates."""
        p = np.asarray(points_camera, dtype=np.float64)
        xy = p[..., :2] / p[..., 2:3]
        if self.distortion is not None:
            xy = self.distortion.distort(xy)
        return np.stack([self.fx * xy[..., 0] + self.cx, self.fy * xy[..., 1] + self.cy], axis=-1)

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """(..., 2) pixel coordinates -> (..., 3) camera-frame directions with z = 1 (undistorted)."""
        px = np.asarray(pixels, dtype=np.float64)
        xy = np.stack([(px[..., 0] - self.cx) / self.fx, (px[..., 1] - self.cy) / self.fy], axis=-1)
        if self.distortion is not None:
            xy = self.distortion.undistort(xy)
        return np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)

    def to_dict(self) -> dict:
        out = {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        if self.distortion is not None:
            out["distortion"] = dataclasses.asdict(self.distortion)
        return out

    @classmethod
    def from_dict(cls, data: dict) -> Intrinsics:
        dist = data.get("distortion")
        return cls(
            width=int(data["width"]),
            height=int(data["height"]),
            fx=float(data["fx"]),
            fy=float(data["fy"]),
            cx=float(data["cx"]),
            cy=float(data["cy"]),
            distortion=Distortion(**dist) if dist else None,
        )
