"""Configuration of a toy world: the preset, the frames and the camera paths.

Two presets: `outdoor` (a paved square ringed by buildings, cameras walking on the ground
plane at eye height) and `indoor` (a furnished room, hand-held cameras moving in 3D).
Every length is in metres; the world frame has z up and the ground / floor at z = 0.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from types import MappingProxyType

PRESETS = ("outdoor", "indoor")
TEST_HEADINGS = ("different", "same")
TEST_PATHS = ("near", "far")

# Per-preset values for the fields whose default is None.
_PRESET_DEFAULTS = MappingProxyType(
    {
        "outdoor": MappingProxyType(
            {
                "area": (40.0, 30.0),
                "room_height": 0.0,
                "camera_height": 1.6,
                "camera_height_swing": 0.0,
                "fov_x_deg": 70.0,
                "n_props": 8,
                "pitch_deg": 0.0,
                "clearance": 1.5,
                "test_path": "far",
                "clutter": 6,
                "clutter_gap": (1.1, 1.6),
            }
        ),
        "indoor": MappingProxyType(
            {
                "area": (9.0, 7.0),
                "room_height": 3.0,
                "camera_height": 1.3,
                "camera_height_swing": 0.4,
                "fov_x_deg": 65.0,
                "n_props": 10,
                "pitch_deg": -12.0,
                "clearance": 0.4,
                "test_path": "near",
                "clutter": 8,
                "clutter_gap": (0.3, 0.42),
            }
        ),
    }
)


@dataclass(frozen=True)
class ToyWorldConfig:
    """A procedural scene with exact geometry. Fields left as None take the preset's value."""

    preset: str = "outdoor"
    """"outdoor" (square with buildings, cameras on a plane) or "indoor" (room, cameras in 3D)."""
    n_train: int = 200
    """Frames on the training path (a smooth "video" loop)."""
    n_test: int = 60
    """Frames on the test path (a different loop, not covered by the training frames)."""
    width: int = 160
    """Image width in pixels."""
    height: int = 120
    """Image height in pixels."""
    fov_x_deg: float | None = None
    """Horizontal field of view in degrees (square pixels, centred principal point); preset 70 / 65."""
    seed: int = 0
    """Seed of the layout, the textures and the path jitter; the same seed gives the same scene."""
    supersample: int = 1
    """Anti-aliasing: render k x k rays per pixel and average them (odd k: 1, 3, 5, ...)."""
    density: float = 1e3
    """Density sigma, per metre, of solid matter (blocks, below the ground, beyond the walls)."""
    area: tuple[float, float] | None = None
    """Outdoor: size (x, y) of the open square; indoor: inner floor size of the room. Preset (40, 30) / (9, 7)."""
    room_height: float | None = None
    """Indoor: ceiling height (the outdoor preset has no ceiling and ignores it). Preset 3.0."""
    camera_height: float | None = None
    """Mean height of the camera centres above the ground. Preset 1.6 / 1.3."""
    camera_height_swing: float | None = None
    """Amplitude of the smooth up-and-down motion of the camera (0 keeps a fixed height). Preset 0 / 0.4."""
    pitch_deg: float | None = None
    """Mean camera pitch, degrees (negative looks down). Preset 0 / -12."""
    n_props: int | None = None
    """Small blocks inside the walkable area (kiosks, statues / furniture). Preset 8 / 10."""
    clearance: float | None = None
    """Least horizontal distance from a camera path to any block, metres. Preset 1.5 / 0.4."""
    test_path: str | None = None
    """"near": a second walk beside the training one (about 0.2 m away indoors, calibrated to the
    7-Scenes redkitchen subset: nearest training camera a median 0.20 m, p90 0.32 m, 12.7 deg apart);
    "far": a smaller loop inside it, 0.6 m and more from every training camera (the earlier default).
    Preset "far" / "near"."""
    clutter: int | None = None
    """Clutter: pillars and furniture outside the training loop, `clutter_gap` from it, so that the
    band LENS places virtual cameras in (d_max) cuts into matter; outdoors two of them are facades.
    0: none. Preset 6 / 8."""
    clutter_gap: tuple[float, float] | None = None
    """Least and most horizontal distance from the training path to a clutter block, metres
    (below `clearance`: cameras may pass clutter closer than other blocks). Preset (1.1, 1.6) / (0.3, 0.42)."""
    test_heading: str = "different"
    """"different": the test loop walks the other way round and looks in other directions than
    the training cameras near it (the hard case: a pose regressor must extrapolate in position
    and orientation); "same": it walks the same way with the training loop's view direction, like
    a second video of the same walk on another line (7-Scenes, Cambridge), so the training
    cameras nearest to a test camera look roughly the same way (LENS copies their orientations)."""

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"toyworld.preset: unknown preset {self.preset!r}, expected one of {PRESETS}")
        for name, value in _PRESET_DEFAULTS[self.preset].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        object.__setattr__(self, "area", tuple(float(a) for a in self.area))
        object.__setattr__(self, "clutter_gap", tuple(float(g) for g in self.clutter_gap))
        self._validate()

    def _validate(self) -> None:
        for name in ("n_train", "width", "height"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"toyworld.{name}: must be a positive integer, got {getattr(self, name)!r}")
        if int(self.n_test) != self.n_test or self.n_test < 0:
            raise ValueError(f"toyworld.n_test: must be a non-negative integer, got {self.n_test!r}")
        if not 0.0 < self.fov_x_deg < 170.0:
            raise ValueError(f"toyworld.fov_x_deg: must lie in (0, 170) degrees, got {self.fov_x_deg!r}")
        if int(self.supersample) != self.supersample or self.supersample < 1 or self.supersample % 2 == 0:
            raise ValueError(f"toyworld.supersample: must be an odd positive integer, got {self.supersample!r}")
        if not self.density > 0:
            raise ValueError(f"toyworld.density: must be positive, got {self.density!r}")
        if len(self.area) != 2 or min(self.area) < 4.0:
            raise ValueError(f"toyworld.area: expected (x, y) sizes of at least 4 m, got {self.area!r}")
        if self.preset == "indoor" and not self.camera_height + self.camera_height_swing + 0.3 < self.room_height:
            raise ValueError(
                f"toyworld.room_height: {self.room_height} m leaves no head room above cameras at up to "
                f"{self.camera_height + self.camera_height_swing} m"
            )
        if not 0.0 <= self.camera_height_swing < self.camera_height:
            raise ValueError(
                f"toyworld.camera_height_swing: must lie in [0, camera_height={self.camera_height}), "
                f"got {self.camera_height_swing!r}"
            )
        if int(self.n_props) != self.n_props or self.n_props < 0:
            raise ValueError(f"toyworld.n_props: must be a non-negative integer, got {self.n_props!r}")
        if self.test_path not in TEST_PATHS:
            raise ValueError(f"toyworld.test_path: expected one of {TEST_PATHS}, got {self.test_path!r}")
        if int(self.clutter) != self.clutter or self.clutter < 0:
            raise ValueError(f"toyworld.clutter: must be a non-negative integer, got {self.clutter!r}")
        if len(self.clutter_gap) != 2 or not 0.2 <= self.clutter_gap[0] <= self.clutter_gap[1]:
            raise ValueError(f"toyworld.clutter_gap: expected (least, most) with 0.2 <= least <= most, "
                             f"got {self.clutter_gap!r}")
        if self.test_heading not in TEST_HEADINGS:
            raise ValueError(f"toyworld.test_heading: expected one of {TEST_HEADINGS}, got {self.test_heading!r}")
        if not self.clearance > 0:
            raise ValueError(f"toyworld.clearance: must be positive, got {self.clearance!r}")

    @property
    def view_clearance(self) -> float:
        """Least distance from a camera to any surface it sees: `clearance`, or the clutter's least gap with clutter."""
        return min(self.clearance, self.clutter_gap[0]) if self.clutter else self.clearance


def toy_world_config(preset: str = "outdoor", **overrides) -> ToyWorldConfig:
    """The preset's configuration with some fields replaced, e.g. `toy_world_config("indoor", n_train=50)`."""
    if preset not in PRESETS:
        raise ValueError(f"toyworld.preset: unknown preset {preset!r}, expected one of {PRESETS}")
    names = {f.name for f in dataclasses.fields(ToyWorldConfig)} - {"preset"}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"toyworld: unknown config field(s) {unknown}; known fields: {sorted(names)}")
    return ToyWorldConfig(preset=preset, **overrides)
