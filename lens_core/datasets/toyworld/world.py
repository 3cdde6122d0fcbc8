"""The toy world: exact ray-cast rendering, density and occupancy, camera paths, a Scene.

World frame: metres, z up, ground / floor at z = 0. Poses are OpenCV camera-to-world
(x right, y down, z forward), as everywhere in the project.
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from lens_core.cameras import Intrinsics, camera_rays, check_poses
from lens_core.datasets.images import ImageFunction
from lens_core.datasets.scene import Scene
from lens_core.datasets.toyworld import geometry
from lens_core.datasets.toyworld.config import ToyWorldConfig, toy_world_config
from lens_core.datasets.toyworld.layout import Layout, build_layout
from lens_core.datasets.toyworld.textures import HORIZON_COLOUR, sky_colour, surface_colour
from lens_core.datasets.toyworld.trajectories import CameraPaths, camera_paths

RAYS_PER_CHUNK = 1 << 16
"""Rays cast at once; bounds the memory of large renders."""


@dataclass(frozen=True, eq=False)
class Render:
    """One rendered view. Pixels that see the sky have depth and distance inf and surface -1."""

    rgb: np.ndarray
    """(H, W, 3) float32 colour in [0, 1]."""
    depth: np.ndarray
    """(H, W) float32 z-depth: distance along the optical axis (camera z) to the surface, metres."""
    distance: np.ndarray
    """(H, W) float32 distance along the pixel's ray from the camera centre, metres."""
    surface: np.ndarray
    """(H, W) int32 id of the surface seen (see ToyWorld.surface_names), -1 for the sky."""


def _as_points(points, what: str = "points") -> np.ndarray:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim < 1 or array.shape[-1] != 3:
        raise ValueError(f"toyworld: {what}: expected shape (..., 3), got {array.shape}")
    return array


class ToyWorld:
    """A procedural scene with exact geometry, built deterministically from a ToyWorldConfig."""

    def __init__(self, config: ToyWorldConfig | None = None) -> None:
        self.config = config if config is not None else ToyWorldConfig()
        self.paths: CameraPaths = camera_paths(self.config)
        self.layout: Layout = build_layout(self.config, self.paths)
        self.train_poses = self.paths.train.poses(self.config.n_train)  # (N_train, 4, 4)
        self.test_poses = self.paths.test.poses(self.config.n_test)  # (N_test, 4, 4)
        self._check_cameras()

    # ---- geometry -------------------------------------------------------------------------
    @property
    def geometry(self) -> geometry.Geometry:
        """The solid boxes and ground plane."""
        return self.layout.geometry

    @property
    def surface_names(self) -> tuple[str, ...]:
        """What each surface id in Render.surface stands for."""
        return self.layout.surface_names

    @property
    def intrinsics(self) -> Intrinsics:
        """The configured camera: width x height, horizontal field of view fov_x_deg."""
        return Intrinsics.from_fov(self.config.width, self.config.height, self.config.fov_x_deg)

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) min and max corners of all boxes (the outdoor ground plane extends beyond them)."""
        corners = self.geometry.boxes.corners().reshape(-1, 3)
        low, high = corners.min(axis=0), corners.max(axis=0)
        if self.geometry.ground:
            low[2] = min(low[2], 0.0)
        return np.stack([low, high])

    def sigma_fn(self, points):
        """Exact density at (..., 3) points: `config.density` per metre in matter, 0 in free space.

        Matter is the inside of blocks, everything below the ground (outdoor) and everything
        beyond the room's walls, floor and ceiling (indoor). Accepts numpy arrays or torch
        tensors (returned as the same type, dtype and device), nerfacc-style.
        """
        if hasattr(points, "detach"):  # a torch tensor
            values = self.sigma_fn(points.detach().cpu().numpy())
            return points.new_tensor(values)
        array = _as_points(points)
        flat = array.reshape(-1, 3)
        sigma = np.where(geometry.occupied(self.geometry, flat), self.config.density, 0.0)
        return sigma.reshape(array.shape[:-1])

    def occupied(self, points) -> np.ndarray:
        """(...,) True where (..., 3) points lie in matter (blocks, below the ground, beyond the walls)."""
        array = _as_points(points)
        return geometry.occupied(self.geometry, array.reshape(-1, 3)).reshape(array.shape[:-1])

    def inside_any_block(self, points) -> np.ndarray:
        """(...,) True where (..., 3) points lie strictly inside a block (not the ground or room shell)."""
        array = _as_points(points)
        return geometry.inside_any_block(self.geometry, array.reshape(-1, 3)).reshape(array.shape[:-1])

    def signed_distance(self, points) -> np.ndarray:
        """(...,) distance from (..., 3) points to the nearest matter, negative inside matter, metres."""
        array = _as_points(points)
        return geometry.signed_distance(self.geometry, array.reshape(-1, 3)).reshape(array.shape[:-1])

    def cast(self, origins, directions) -> geometry.RayHits:
        """First hits of rays: origins (N, 3) or (1, 3), directions (N, 3) (normalised here)."""
        origins = _as_points(origins, "origins").reshape(-1, 3)
        directions = _as_points(directions, "directions").reshape(-1, 3)
        directions = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
        return geometry.cast_rays(self.geometry, origins, directions)

    # ---- rendering ------------------------------------------------------------------------
    def shade(self, directions: np.ndarray, hits: geometry.RayHits, pixel_angle: float) -> np.ndarray:
        """(N, 3) colours of rays with unit directions (N, 3) and their hits; pixel_angle = 1 / focal."""
        layout = self.layout
        hit = hits.hit
        colour = np.empty((hit.shape[0], 3))
        colour[~hit] = sky_colour(directions[~hit], layout.light, layout.sky_key)
        if not np.any(hit):
            return colour
        face = hits.face[hit]
        box = hits.box[hit]
        on_box = layout.face_surface[np.maximum(box, 0), np.maximum(face, 0)]
        surface = np.where(box >= 0, on_box, layout.ground_surface)
        normal = hits.normal[hit]
        t = hits.t[hit]
        cos_incidence = np.abs(np.sum(normal * directions[hit], axis=-1))
        footprint = t * pixel_angle / np.maximum(cos_incidence, 0.1)  # metres per pixel on the surface
        albedo = surface_colour(layout.materials, surface, face, hits.uv[hit], footprint)
        # Per-face constant light: hemisphere-lambertian factor from one fixed light direction.
        light = layout.ambient + layout.diffuse * 0.5 * (1.0 + normal @ layout.light)
        lit = albedo * light[:, None]
        haze = 1.0 - np.exp(-t / layout.fog_distance)  # 0 indoors (fog_distance inf)
        colour[hit] = lit * (1 - haze[:, None]) + HORIZON_COLOUR * haze[:, None]
        return colour

    def render(self, c2w, intrinsics: Intrinsics | None = None, supersample: int | None = None) -> Render:
        """Render one OpenCV camera-to-world pose (4, 4) with any intrinsics (default: the config's).

        With supersample k (odd), k x k rays per pixel are averaged for the colour; depth and
        distance come from the central ray, which passes through the pixel centre. A camera
        inside a block (never one on the presets' paths) sees that block's inner faces.
        """
        pose = check_poses(np.asarray(c2w, dtype=np.float64)[None], "c2w")[0]
        intrinsics = self.intrinsics if intrinsics is None else intrinsics
        k = self.config.supersample if supersample is None else int(supersample)
        if k < 1 or k % 2 == 0:
            raise ValueError(f"toyworld.render: supersample must be an odd positive integer, got {supersample!r}")
        fine = intrinsics if k == 1 else intrinsics.resized(intrinsics.width * k, intrinsics.height * k)
        rays = camera_rays(pose, fine)
        n = len(rays)
        rgb, distance, surface = np.empty((n, 3)), np.empty(n), np.empty(n, dtype=np.int32)
        origin = pose[None, :3, 3]  # (1, 3): every ray starts at the camera centre
        for start in range(0, n, RAYS_PER_CHUNK):
            part = slice(start, start + RAYS_PER_CHUNK)
            hits = geometry.cast_rays(self.geometry, origin, rays.directions[part])
            rgb[part] = self.shade(rays.directions[part], hits, 1.0 / fine.fx)
            distance[part] = hits.t
            surface[part] = self._surface_ids(hits)
        depth = distance * rays.depth_scale
        h, w = intrinsics.height, intrinsics.width
        rgb = rgb.reshape(h, k, w, k, 3).mean(axis=(1, 3))
        centre = k // 2

        def pick(values: np.ndarray) -> np.ndarray:  # (H*k*W*k,) -> (H, W) at the central rays
            return values.reshape(h * k, w * k)[centre::k, centre::k]

        return Render(
            rgb=np.clip(rgb, 0.0, 1.0).astype(np.float32),
            depth=pick(depth).astype(np.float32),
            distance=pick(distance).astype(np.float32),
            surface=pick(surface).astype(np.int32),
        )

    def _surface_ids(self, hits: geometry.RayHits) -> np.ndarray:
        ids = np.full(hits.t.shape[0], -1, dtype=np.int32)
        on_box = hits.box >= 0
        ids[on_box] = self.layout.face_surface[hits.box[on_box], hits.face[on_box]]
        ids[hits.ground] = self.layout.ground_surface
        return ids

    def render_images(
        self, poses, intrinsics: Intrinsics | None = None, progress: bool | None = None
    ) -> np.ndarray:
        """(N, H, W, 3) float32 true images at any (N, 4, 4) poses: the oracle for LENS virtual cameras."""
        poses = check_poses(poses, "poses")
        intrinsics = self.intrinsics if intrinsics is None else intrinsics
        disable = not sys.stderr.isatty() if progress is None else not progress
        out = np.empty((poses.shape[0], intrinsics.height, intrinsics.width, 3), dtype=np.float32)
        for i in tqdm(range(poses.shape[0]), desc="toyworld render", unit="view", disable=disable):
            out[i] = self.render(poses[i], intrinsics).rgb
        return out

    def nearest_surface_in_view(self, poses, grid: int = 5, intrinsics: Intrinsics | None = None) -> np.ndarray:
        """(N,) least ray distance over a grid x grid spread of rays across each view, metres."""
        poses = check_poses(poses, "poses")
        intrinsics = self.intrinsics if intrinsics is None else intrinsics
        u = (np.arange(grid) + 0.5) / grid * intrinsics.width
        v = (np.arange(grid) + 0.5) / grid * intrinsics.height
        pixels = np.stack(np.meshgrid(u, v, indexing="xy"), axis=-1).reshape(-1, 2)
        out = np.empty(poses.shape[0])
        for i, pose in enumerate(poses):
            rays = camera_rays(pose, intrinsics, pixels)
            out[i] = np.min(geometry.cast_rays(self.geometry, pose[None, :3, 3], rays.directions).t)
        return out

    def _check_cameras(self) -> None:
        """Every camera stands 0.3 m (or `clearance` if less) clear of matter and sees nothing closer than
        `config.view_clearance`."""
        limit = self.config.view_clearance
        for split, poses in (("train", self.train_poses), ("test", self.test_poses)):
            if poses.shape[0] == 0:
                continue
            room = self.signed_distance(poses[:, :3, 3])
            view = self.nearest_surface_in_view(poses)
            bad = np.flatnonzero((room < min(limit, 0.3)) | (view < limit))
            if bad.size:
                i = int(bad[0])
                raise ValueError(
                    f"toyworld: {split} camera {i} stands {room[i]:.2f} m from matter and sees a surface "
                    f"{view[i]:.2f} m away (clearance {limit} m); enlarge `area` or reduce `n_props`"
                )

    # ---- scene ----------------------------------------------------------------------------
    def _render_frame(self, poses: np.ndarray, intrinsics: Intrinsics, index: int) -> np.ndarray:
        return self.render(poses[index], intrinsics).rgb

    def scene(self) -> Scene:
        """The training and test frames as a Scene whose images are rendered when loaded."""
        cfg = self.config
        poses = np.concatenate([self.train_poses, self.test_poses])
        intrinsics = self.intrinsics
        split = ("train",) * cfg.n_train + ("test",) * cfg.n_test
        names = tuple(f"train/{i:06d}.png" for i in range(cfg.n_train)) + tuple(
            f"test/{i:06d}.png" for i in range(cfg.n_test)
        )
        render = functools.partial(self._render_frame, poses, intrinsics)
        return Scene(
            name=f"toyworld-{cfg.preset}-seed{cfg.seed}",
            poses=poses,
            intrinsics=(intrinsics,) * len(poses),
            split=split,
            images=ImageFunction(render, len(poses)),
            image_names=names,
            source_format="toyworld",
            metric_scale=1.0,
        )


def make_world(preset: str = "outdoor", **overrides) -> ToyWorld:
    """A toy world from a preset, e.g. `make_world("indoor", seed=3)`; see ToyWorldConfig for fields."""
    return ToyWorld(toy_world_config(preset, **overrides))


def make_scene(
    preset: str = "outdoor",
    n_train: int | None = None,
    n_test: int | None = None,
    width: int = 160,
    height: int = 120,
    seed: int = 0,
    **overrides,
) -> Scene:
    """A toy-world Scene (train then test frames, images rendered lazily, metric_scale 1.0)."""
    counts = {k: v for k, v in (("n_train", n_train), ("n_test", n_test)) if v is not None}
    return make_world(preset, width=width, height=height, seed=seed, **counts, **overrides).scene()

