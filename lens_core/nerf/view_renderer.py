"""Render any poses with any appearance: static scene only, chunked, deterministic.

Poses are camera-to-world in scene coordinates and OpenCV axes (the project convention);
the renderer converts them with the model's recorded SceneNormalization. An appearance is
one training image's embedding (`single_appearance`), a convex mix of several
(`interpolated_appearance`, and `random_interpolation` as LENS sec. 3.4), or None for the
mean embedding. Anything with `ids` and `weights` (lens_core.lens.pose_query.AppearanceSpec)
is accepted. Rendering never jitters samples, so a view depends only on its inputs.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from tqdm import tqdm

from lens_core.cameras import Intrinsics, RayBundle, camera_rays
from lens_core.nerf.bounds import SceneBounds
from lens_core.nerf.model import NerfW, RenderOutput
from lens_core.nerf.rays import RayBatch


class AppearanceLike(Protocol):
    """A convex mix of training appearance embeddings (ids with weights summing to 1)."""

    ids: tuple[int, ...]
    weights: tuple[float, ...]


Appearance = AppearanceLike | int | None
"""Per view: a mix, one training appearance id, or None for the mean embedding."""


@dataclass(frozen=True)
class AppearanceMix:
    """sum_k weights[k] * embedding_a[ids[k]]."""

    ids: tuple[int, ...]
    """Training appearance ids (Scene.appearance_ids values)."""
    weights: tuple[float, ...]
    """Convex weights, one per id."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "ids", tuple(int(i) for i in self.ids))
        object.__setattr__(self, "weights", tuple(float(w) for w in self.weights))
        check_appearance(self, "appearance")


def single_appearance(appearance_id: int) -> AppearanceMix:
    """The embedding of one training image."""
    return AppearanceMix((appearance_id,), (1.0,))


def interpolated_appearance(id_a: int, id_b: int, weight_b: float) -> AppearanceMix:
    """(1 - w) * embedding[a] + w * embedding[b]."""
    return AppearanceMix((id_a, id_b), (1.0 - weight_b, weight_b))


def random_interpolation(ids: Sequence[int], rng: np.random.Generator) -> AppearanceMix:
    """LENS sec. 3.4: two distinct training ids drawn at random, mixed with w ~ U[0, 1]."""
    ids = list(ids)
    if len(ids) < 2:
        return single_appearance(ids[0])
    a, b = rng.choice(len(ids), size=2, replace=False)
    return interpolated_appearance(ids[int(a)], ids[int(b)], float(rng.uniform(0.0, 1.0)))


def check_appearance(spec: AppearanceLike, where: str) -> None:
    """ValueError naming `where` unless ids and weights match and the weights are convex."""
    if len(spec.ids) == 0 or len(spec.ids) != len(spec.weights):
        raise ValueError(f"{where}: needs as many weights as ids (at least one), got {spec.ids} / {spec.weights}")
    weights = np.asarray(spec.weights, dtype=np.float64)
    if np.any(weights < 0) or abs(weights.sum() - 1.0) > 1e-6:
        raise ValueError(f"{where}: weights must be >= 0 and sum to 1, got {list(spec.weights)}")


@dataclass
class RenderedView:
    """One rendered image."""

    rgb: np.ndarray
    """(H, W, 3) float32 colour in [0, 1]."""
    depth: np.ndarray
    """(H, W) float32 expected depth along the optical axis (z), scene units (sum_k w_k z_k)."""
    accumulation: np.ndarray
    """(H, W) float32 accumulated opacity in [0, 1]."""


def default_device() -> torch.device:
    """CUDA when present, else the CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


CPU_CHUNK_RAYS = 1024
"""Rays per forward pass on the CPU: with `lens_core.heap` applied, a 64x48 view took 1.28 s against 1.59 s at 8192
rays with glibc's defaults (`bench/results/render_chunk.json`)."""
ACCELERATOR_CHUNK_RAYS = 8192
"""Rays per forward pass on CUDA (bounds GPU memory)."""


def default_chunk_rays(device: torch.device | str) -> int:
    """Rays per forward pass for `device`: CPU_CHUNK_RAYS on the CPU, ACCELERATOR_CHUNK_RAYS elsewhere."""
    return CPU_CHUNK_RAYS if torch.device(device).type == "cpu" else ACCELERATOR_CHUNK_RAYS


class NerfRenderer:
    """Renders views of a trained model in chunks of rays (memory bounded by `chunk`)."""

    def __init__(self, model: NerfW, bounds: SceneBounds, chunk: int = 4096, device: torch.device | str | None = None):
        if chunk <= 0:
            raise ValueError(f"chunk: must be positive, got {chunk}")
        self.device = torch.device(device) if device is not None else default_device()
        self.model = model.to(self.device).eval()
        self.bounds = bounds
        self.chunk = chunk

    @torch.no_grad()
    def render_rays(self, rays: RayBatch) -> RenderOutput:
        """Render rays chunk by chunk (no transient embedding: static scene)."""
        parts = [
            self.model(rays.select(slice(i, i + self.chunk)).to(self.device)) for i in range(0, len(rays), self.chunk)
        ]
        return RenderOutput(
            rgb=torch.cat([p.rgb for p in parts]),
            depth=torch.cat([p.depth for p in parts]),
            accumulation=torch.cat([p.accumulation for p in parts]),
            samples_evaluated=sum(p.samples_evaluated for p in parts),
        )

    def appearance_vector(self, appearance: Appearance, where: str = "appearance") -> torch.Tensor | None:
        """The (N_a,) embedding of an appearance spec."""
        if appearance is None:
            return self.model.mean_appearance()
        spec = single_appearance(appearance) if isinstance(appearance, int | np.integer) else appearance
        check_appearance(spec, where)
        try:
            return self.model.mixed_appearance(spec.ids, spec.weights)
        except KeyError as exc:
            raise ValueError(f"{where}: {exc.args[0]}") from None

    def view_rays(
        self, c2w: np.ndarray, intrinsics: Intrinsics, appearance: Appearance, where: str = "view"
    ) -> RayBatch:
        """Rays of one pose (scene coordinates, OpenCV axes) in NeRF space."""
        return self._rays(camera_rays(self.bounds.normalization.poses_to_nerf(c2w), intrinsics), appearance, where)

    def _rays(self, bundle: RayBundle, appearance: Appearance, where: str) -> RayBatch:
        n = len(bundle)
        code = self.appearance_vector(appearance, f"{where}.appearance")
        return RayBatch(
            origins=torch.as_tensor(bundle.origins, dtype=torch.float32),
            directions=torch.as_tensor(bundle.directions, dtype=torch.float32),
            near=torch.full((n,), self.bounds.near),
            far=torch.full((n,), self.bounds.far),
            appearance=None if code is None else code.detach().cpu().expand(n, -1),
        )

    def render_view(self, c2w: np.ndarray, intrinsics: Intrinsics, appearance: Appearance = None,
                    where: str = "view") -> RenderedView:
        """One image: RGB, z-depth in scene units and accumulated opacity."""
        bundle = camera_rays(self.bounds.normalization.poses_to_nerf(c2w), intrinsics)
        out = self.render_rays(self._rays(bundle, appearance, where))
        h, w = intrinsics.height, intrinsics.width
        distance = out.depth.cpu().numpy() / self.bounds.normalization.scale  # NeRF units -> scene units
        return RenderedView(
            rgb=out.rgb.cpu().numpy().reshape(h, w, 3).astype(np.float32),
            depth=(distance * bundle.depth_scale).reshape(h, w).astype(np.float32),
            accumulation=out.accumulation.cpu().numpy().reshape(h, w).astype(np.float32),
        )

    def iter_views(
        self, poses: np.ndarray, intrinsics: Sequence[Intrinsics], appearance: Sequence[Appearance] | None = None,
        progress: bool = False,
    ) -> Iterator[RenderedView]:
        """Render views one at a time (only one view is held in memory)."""
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"poses: expected shape (N, 4, 4), got {poses.shape}")
        n = poses.shape[0]
        specs: Sequence[Appearance] = [None] * n if appearance is None else appearance
        for name, seq in (("intrinsics", intrinsics), ("appearance", specs)):
            if len(seq) != n:
                raise ValueError(f"{name}: {len(seq)} entries for {n} poses")
        for i in tqdm(range(n), desc="render", unit="view", disable=not progress):
            yield self.render_view(poses[i], intrinsics[i], specs[i], where=f"view[{i}]")


def render_views(
    model: NerfW, bounds: SceneBounds, poses: np.ndarray, intrinsics: Sequence[Intrinsics],
    appearance: Sequence[Appearance] | None = None, chunk: int = 4096, device: torch.device | str | None = None,
    progress: bool = False,
) -> list[RenderedView]:
    """Render every pose (N, 4, 4) with its intrinsics and appearance; see `NerfRenderer`."""
    renderer = NerfRenderer(model, bounds, chunk=chunk, device=device)
    return list(renderer.iter_views(poses, intrinsics, appearance, progress=progress))


def scene_sigma_fn(model: NerfW, bounds: SceneBounds, chunk: int = 65536) -> Callable[[np.ndarray], np.ndarray]:
    """(N, 3) scene points -> (N,) static density per scene unit (SceneNormalization.density_from_nerf).

    The same density query that builds the occupancy grid; LENS's density volume reads it.
    """
    normalization = bounds.normalization
    device = next(model.parameters()).device

    @torch.no_grad()
    def sigma(points_scene: np.ndarray) -> np.ndarray:
        points = np.asarray(points_scene, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points: expected shape (N, 3), got {points.shape}")
        nerf = torch.as_tensor(normalization.points_to_nerf(points), dtype=torch.float32)
        out = [model.static_density(nerf[i : i + chunk].to(device)).cpu() for i in range(0, nerf.shape[0], chunk)]
        density = torch.cat(out).numpy() if out else np.zeros(0, dtype=np.float32)
        return normalization.density_from_nerf(density.astype(np.float64))

    return sigma


class PoseQueryLike(Protocol):
    """What the renderer reads from a lens_core.lens.pose_query.PoseQuery."""

    names: tuple[str, ...]
    poses: np.ndarray
    intrinsics: tuple[Intrinsics, ...]
    appearance: tuple[AppearanceLike, ...]


def iter_pose_query(
    renderer: NerfRenderer, query: PoseQueryLike, progress: bool = False
) -> Iterator[tuple[str, RenderedView]]:
    """(name, view) for every frame of a pose query, in order, one view in memory at a time."""
    views = renderer.iter_views(query.poses, query.intrinsics, query.appearance, progress=progress)
    yield from zip(query.names, views, strict=True)
