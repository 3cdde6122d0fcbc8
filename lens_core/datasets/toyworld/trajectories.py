"""Camera paths: smooth "video" loops with smooth jitter of heading, pitch, roll and height.

The training split walks one loop and the test split another one that it never meets,
looking in other directions, as in 7-Scenes and Cambridge Landmarks where test positions
are not covered by training. Frames are spaced evenly by arc length, so consecutive
frames are close together. Every jitter is a periodic sum of a few harmonics of the loop
phase, so it is smooth and closes on itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lens_core.cameras import make_pose
from lens_core.datasets.toyworld.config import ToyWorldConfig

_DENSE = 2048  # polyline samples per loop for arc length and clearance


@dataclass(frozen=True, eq=False)
class PeriodicSignal:
    """A smooth 2 pi-periodic signal: sum_k a_k sin(k theta + phi_k), harmonics 1..K."""

    amplitudes: np.ndarray
    """(K,) amplitude of harmonic k = 1..K."""
    phases: np.ndarray
    """(K,) phase of each harmonic, radians."""

    @classmethod
    def random(cls, rng: np.random.Generator, peak: float, harmonics: int = 5) -> PeriodicSignal:
        """A signal whose largest absolute value over a period is `peak`."""
        k = np.arange(1, harmonics + 1)
        amplitudes = rng.uniform(0.2, 1.0, harmonics) / k
        phases = rng.uniform(0, 2 * np.pi, harmonics)
        signal = cls(amplitudes, phases)
        top = np.max(np.abs(signal(np.linspace(0, 2 * np.pi, 512)))) if peak > 0 else 1.0
        return cls(amplitudes * (peak / top), phases)

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        k = np.arange(1, self.amplitudes.shape[0] + 1)
        return np.sum(self.amplitudes * np.sin(np.multiply.outer(theta, k) + self.phases), axis=-1)


@dataclass(frozen=True, eq=False)
class LoopPath:
    """A closed camera path: a wobbly ellipse on the ground plane plus height and view direction."""

    centre: tuple[float, float]
    """Ellipse centre (x, y), metres."""
    radii: tuple[float, float]
    """Ellipse semi-axes before rotation, metres."""
    angle: float
    """Rotation of the ellipse about z, radians."""
    wobble: PeriodicSignal
    """Relative change of the radius with the loop phase (e.g. peak 0.05 = +-5 %)."""
    clockwise: bool
    """Walking direction seen from above."""
    height: float
    """Mean camera height above z = 0, metres."""
    height_swing: PeriodicSignal
    """Camera height minus the mean, metres."""
    heading_offset: float
    """View direction relative to the walking direction, radians (positive turns left)."""
    heading_jitter: PeriodicSignal
    """Smooth heading jitter, radians."""
    pitch: float
    """Mean pitch, radians (negative looks down)."""
    pitch_jitter: PeriodicSignal
    """Smooth pitch jitter, radians."""
    roll_jitter: PeriodicSignal
    """Smooth roll, radians."""

    def xy(self, theta: np.ndarray) -> np.ndarray:
        """(N, 2) ground positions at loop phases theta (N,)."""
        scale = 1.0 + self.wobble(theta)
        ex, ey = self.radii[0] * scale * np.cos(theta), self.radii[1] * scale * np.sin(theta)
        cos, sin = np.cos(self.angle), np.sin(self.angle)
        return np.stack([self.centre[0] + cos * ex - sin * ey, self.centre[1] + sin * ex + cos * ey], axis=-1)

    def polyline(self, n: int = _DENSE) -> np.ndarray:
        """(n, 2) dense points along the loop (for clearance checks)."""
        return self.xy(np.linspace(0.0, 2 * np.pi, n, endpoint=False))

    def phases(self, n: int) -> np.ndarray:
        """(n,) loop phases of n frames spaced evenly by arc length, in walking order."""
        if n == 0:
            return np.zeros(0)
        theta = np.linspace(0.0, 2 * np.pi, _DENSE + 1)
        steps = np.linalg.norm(np.diff(self.xy(theta), axis=0), axis=-1)
        arc = np.concatenate([[0.0], np.cumsum(steps)])  # (DENSE + 1,)
        wanted = np.arange(n) * (arc[-1] / n)
        if self.clockwise:
            wanted = (arc[-1] - wanted) % arc[-1]
        return np.interp(wanted, arc, theta)

    def poses(self, n: int) -> np.ndarray:
        """(n, 4, 4) OpenCV camera-to-world poses of n frames along the loop."""
        theta = self.phases(n)
        xy = self.xy(theta)
        step = 1e-4 * (-1.0 if self.clockwise else 1.0)
        tangent = self.xy(theta + step) - self.xy(theta - step)  # walking direction
        walk_heading = np.arctan2(tangent[:, 1], tangent[:, 0])
        heading = walk_heading + self.heading_offset + self.heading_jitter(theta)
        pitch = self.pitch + self.pitch_jitter(theta)
        centres = np.column_stack([xy, self.height + self.height_swing(theta)])
        return poses_from_angles(centres, heading, pitch, self.roll_jitter(theta))


def poses_from_angles(centres: np.ndarray, heading: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N, 4, 4) OpenCV camera-to-world poses with z up in the world.

    heading: angle of the view direction in the xy plane from +x towards +y; pitch: elevation
    of the view direction; roll: turn about the optical axis. All (N,) radians.
    """
    forward = np.stack([np.cos(pitch) * np.cos(heading), np.cos(pitch) * np.sin(heading), np.sin(pitch)], axis=-1)
    right = np.stack([np.sin(heading), -np.cos(heading), np.zeros_like(heading)], axis=-1)  # forward x up
    down = np.cross(forward, right)
    cos, sin = np.cos(roll)[:, None], np.sin(roll)[:, None]
    rolled_right = cos * right + sin * down  # R @ R_z(roll), camera z = forward
    rolled_down = -sin * right + cos * down
    return make_pose(np.stack([rolled_right, rolled_down, forward], axis=-1), centres)


@dataclass(frozen=True, eq=False)
class CameraPaths:
    """The training and test loops of one toy world."""

    train: LoopPath
    """Path of the training "video"."""
    test: LoopPath
    """Path of the test frames, apart from the training path."""


def camera_paths(config: ToyWorldConfig) -> CameraPaths:
    """The two loops of a preset; they depend on the seed but not on the frame counts."""
    rng = np.random.default_rng([config.seed, 2])
    hx, hy = config.area[0] / 2, config.area[1] / 2
    deg = np.radians
    swing = config.camera_height_swing
    if config.preset == "outdoor":
        # Train walks the outer loop anticlockwise looking ahead; test walks an inner loop
        # clockwise, looking out to its left (towards the buildings) at 35 degrees.
        train_shape = dict(centre=(0.0, 0.0), radii=(0.62 * hx, 0.58 * hy), angle=0.0, clockwise=False)
        test_shape = dict(centre=(0.05 * hx, -0.04 * hy), radii=(0.3 * hx, 0.28 * hy), angle=deg(15), clockwise=True)
        train_view, test_view = dict(heading_offset=0.0), dict(heading_offset=deg(35))
        heading_peak, pitch_peak, roll_peak = deg(30), deg(4), deg(2)
    else:
        # Indoor: train walks a loop anticlockwise looking inwards across the room (65 degrees
        # left of ahead); test walks a smaller loop clockwise inside the training cameras' box
        # (as in 7-Scenes, where test frames lie in the region the training video covers),
        # looking 50 degrees right of ahead (inwards, from elsewhere and another angle).
        train_shape = dict(centre=(0.0, 0.0), radii=(0.49 * hx, 0.46 * hy), angle=0.0, clockwise=False)
        test_shape = dict(centre=(0.0, 0.0), radii=(0.34 * hx, 0.30 * hy), angle=deg(4), clockwise=True)
        train_view, test_view = dict(heading_offset=deg(65)), dict(heading_offset=deg(-50))
        heading_peak, pitch_peak, roll_peak = deg(30), deg(8), deg(4)

    if config.test_heading == "same":
        test_shape["clockwise"], test_view = train_shape["clockwise"], dict(train_view)

    def loop(shape: dict, view: dict) -> LoopPath:
        return LoopPath(
            **shape,
            **view,
            wobble=PeriodicSignal.random(rng, 0.04, harmonics=3),
            height=config.camera_height,
            height_swing=PeriodicSignal.random(rng, swing, harmonics=4),
            heading_jitter=PeriodicSignal.random(rng, heading_peak, harmonics=7),
            pitch=deg(config.pitch_deg),
            pitch_jitter=PeriodicSignal.random(rng, pitch_peak, harmonics=6),
            roll_jitter=PeriodicSignal.random(rng, roll_peak, harmonics=6),
        )

    return CameraPaths(train=loop(train_shape, train_view), test=loop(test_shape, test_view))
