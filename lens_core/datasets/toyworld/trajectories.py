"""Camera paths: smooth "video" loops with smooth jitter of heading, pitch, roll and height.

The training split walks one loop. The test split walks either a second walk beside it
("near", the indoor default: a loop about 0.2 m inside the training one that shares its
height and view motion plus its own smaller jitter, calibrated to the 7-Scenes redkitchen
geometry, test to nearest training camera a median 0.20 m, 90th percentile 0.32 m, 12.7 deg
between optical axes) or another loop that it never meets ("far": the smaller inner loop,
0.6 m and more from every training camera). Frames are spaced evenly by arc length, so consecutive
frames are close together. Every jitter is a periodic sum of a few harmonics of the loop
phase, so it is smooth and closes on itself.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from lens_core.cameras import make_pose
from lens_core.datasets.toyworld.config import ToyWorldConfig

_DENSE = 2048  # polyline samples per loop for arc length and clearance

NEAR_INSET = MappingProxyType({"indoor": 0.15, "outdoor": 1.0})
"""test_path "near": how far inside the training loop the test loop runs (each semi-axis shorter by this), metres."""
NEAR_OWN_FRACTIONS = (2.5, 0.6, 1.2, 1.0, 1.0)
"""test_path "near": the test loop's own wobble, height, heading, pitch and roll jitter as fractions of the
training loop's peaks (added to the training loop's motion)."""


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

    def plus(self, other: PeriodicSignal) -> PeriodicSignal:
        """The sum of two signals as one: per harmonic, a sin(k t + p) + b sin(k t + q) = |z| sin(k t + arg z)
        with z = a e^{ip} + b e^{iq} (phasor addition)."""
        size = max(self.amplitudes.shape[0], other.amplitudes.shape[0])

        def phasors(signal: PeriodicSignal) -> np.ndarray:
            z = np.zeros(size, dtype=np.complex128)
            z[: signal.amplitudes.shape[0]] = signal.amplitudes * np.exp(1j * signal.phases)
            return z

        total = phasors(self) + phasors(other)
        return PeriodicSignal(np.abs(total), np.angle(total))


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

    if config.test_path == "near":
        test_shape = dict(train_shape, radii=tuple(r - NEAR_INSET[config.preset] for r in train_shape["radii"]),
                          clockwise=True)
    if config.test_heading == "same":
        test_shape["clockwise"], test_view = train_shape["clockwise"], dict(train_view)

    def loop(shape: dict, view: dict, peaks: tuple[float, float, float, float, float]) -> LoopPath:
        wobble, height, heading, pitch, roll = peaks
        return LoopPath(
            **shape,
            **view,
            wobble=PeriodicSignal.random(rng, wobble, harmonics=3),
            height=config.camera_height,
            height_swing=PeriodicSignal.random(rng, height, harmonics=4),
            heading_jitter=PeriodicSignal.random(rng, heading, harmonics=7),
            pitch=deg(config.pitch_deg),
            pitch_jitter=PeriodicSignal.random(rng, pitch, harmonics=6),
            roll_jitter=PeriodicSignal.random(rng, roll, harmonics=6),
        )

    train = loop(train_shape, train_view, (0.04, swing, heading_peak, pitch_peak, roll_peak))
    if config.test_path == "far":
        return CameraPaths(train=train, test=loop(test_shape, test_view, (0.04, swing, heading_peak, pitch_peak,
                                                                          roll_peak)))
    # A second walk beside the first: the training loop's motion plus a smaller motion of its own.
    own = loop(test_shape, test_view, tuple(f * p for f, p in zip(NEAR_OWN_FRACTIONS, (
        0.04, swing, heading_peak, pitch_peak, roll_peak), strict=True)))
    test = dataclasses.replace(
        own,
        wobble=train.wobble.plus(own.wobble),
        height_swing=train.height_swing.plus(own.height_swing),
        heading_jitter=train.heading_jitter.plus(own.heading_jitter),
        pitch_jitter=train.pitch_jitter.plus(own.pitch_jitter),
        roll_jitter=train.roll_jitter.plus(own.roll_jitter),
    )
    return CameraPaths(train=train, test=test)
