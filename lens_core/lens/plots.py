"""Pictures of the LENS camera placement (for the CLI, the API and the reports), as PNG.

`plot_top_down` is in the style of the paper's figure 4: looking down on the scene, dense
points in grey, training cameras green, test cameras blue and virtual cameras red, each with
a short arrow along its viewing direction.
`plot_density_slice` shows one horizontal slice of the density volume. Both draw with
matplotlib's Agg canvas (no display, no pyplot state) and return the PNG bytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from lens_core.lens.virtual_cameras import estimate_up, fit_camera_plane
from lens_core.lens.volume import DensityVolume
from lens_pictures.png import figure_png

MAX_PLOTTED_POINTS = 150_000
"""Dense points drawn at most (every k-th point beyond that)."""
MAX_HEADINGS = 300
"""Heading arrows drawn at most per kind of camera (every k-th camera beyond that)."""
GREY, GREEN, BLUE, RED = "#9a9a9a", "#1a9641", "#2b6fd6", "#d7191c"


@dataclass(frozen=True, eq=False)
class TopDownFrame:
    """Axes of the top-down view: x, y on screen and up out of it."""

    x_axis: np.ndarray
    """(3,) world direction drawn left to right."""
    y_axis: np.ndarray
    """(3,) world direction drawn bottom to top."""
    up: np.ndarray
    """(3,) world up (toward the viewer)."""
    labels: tuple[str, str]
    """Names of the screen axes ("x", "-z", ... when they are world axes)."""

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 2) screen coordinates."""
        return np.asarray(points, dtype=np.float64).reshape(-1, 3) @ np.stack([self.x_axis, self.y_axis]).T

    def height(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N,) height along up."""
        return np.asarray(points, dtype=np.float64).reshape(-1, 3) @ self.up


def top_down_frame(train_poses: np.ndarray) -> TopDownFrame:
    """Up from the cameras' mean image-down axis (PCA normal if that cancels).

    When up is within 25 degrees of a world axis, the screen x axis is the next world axis
    (x for z-up scenes, so the plot keeps the scene's own axes); otherwise it follows the
    cameras' largest spread.
    """
    centres = np.asarray(train_poses, dtype=np.float64)[:, :3, 3]
    up_hint = estimate_up(train_poses)
    plane = fit_camera_plane(centres, up_hint)
    up = plane.normal if up_hint is None else up_hint
    dominant = int(np.argmax(np.abs(up)))
    along = np.eye(3)[(dominant + 1) % 3] if abs(up[dominant]) > np.cos(np.radians(25)) else plane.axes[0]
    x_axis = along - (along @ up) * up
    if np.linalg.norm(x_axis) < 1e-6:
        x_axis = plane.axes[1] - (plane.axes[1] @ up) * up
    x_axis = x_axis / np.linalg.norm(x_axis)
    y_axis = np.cross(up, x_axis)
    return TopDownFrame(x_axis=x_axis, y_axis=y_axis, up=up, labels=(_axis_name(x_axis, "a"), _axis_name(y_axis, "b")))


def _axis_name(direction: np.ndarray, fallback: str) -> str:
    """"x", "-y", ... for a direction within 25 degrees of a world axis, else `fallback`."""
    dominant = int(np.argmax(np.abs(direction)))
    if abs(direction[dominant]) < np.cos(np.radians(25)):
        return fallback
    return ("-" if direction[dominant] < 0 else "") + "xyz"[dominant]


def points_at_camera_height(
    frame: TopDownFrame, points: np.ndarray, camera_heights: np.ndarray, margin: float
) -> np.ndarray:
    """The (M, 3) points whose height lies within [min camera height - margin, max + margin]."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    height = frame.height(points)
    return points[(height >= camera_heights.min() - margin) & (height <= camera_heights.max() + margin)]


def _legend(axes) -> None:
    """Legend under the plot, where it hides no data."""
    axes.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2, fontsize=8, markerscale=3, frameon=False)


def _thin(points: np.ndarray, limit: int = MAX_PLOTTED_POINTS) -> np.ndarray:
    step = max(1, int(np.ceil(len(points) / limit)))
    return points[::step]


def heading_arrows(frame: TopDownFrame, poses: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) arrow tails at the camera centres and (N, 2) arrow vectors: each camera's optical axis (the third
    column of its camera-to-world rotation, OpenCV) projected onto the screen and scaled to `length`; a camera
    looking straight up or down gets a zero vector."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    tails = frame.project(poses[:, :3, 3])
    forward = frame.project(poses[:, :3, 2])  # (N, 2)
    norm = np.linalg.norm(forward, axis=1, keepdims=True)
    vectors = np.where(norm > 1e-6, forward / np.maximum(norm, 1e-12) * length, 0.0)
    return tails, vectors


def plot_top_down(
    train_poses: np.ndarray,
    virtual_positions: np.ndarray,
    dense_points: np.ndarray | None = None,
    test_centres: np.ndarray | None = None,
    height_margin: float | None = None,
    title: str = "LENS virtual cameras",
    unit: str = "scene units",
    path: str | Path | None = None,
    virtual_poses: np.ndarray | None = None,
    test_poses: np.ndarray | None = None,
) -> bytes:
    """Figure-4-style top-down view as PNG bytes (also written to `path` when given).

    Only dense points within the cameras' height range +- `height_margin` are drawn (the
    obstacles at camera height, not the ground or ceiling under and over them); None
    means 5% of the training cameras' horizontal extent. Each training camera, and each virtual and test camera
    whose pose is given, carries a short arrow along its viewing direction: LENS copies and jitters the nearest
    training camera's orientation, and the arrows show where that sends each view (at most MAX_HEADINGS arrows
    per kind, evenly thinned).
    """
    frame = top_down_frame(train_poses)
    train_centres = np.asarray(train_poses, dtype=np.float64)[:, :3, 3]
    virtual_positions = np.asarray(virtual_positions, dtype=np.float64).reshape(-1, 3)
    train_xy, virtual_xy = frame.project(train_centres), frame.project(virtual_positions)
    if height_margin is None:
        height_margin = 0.05 * float(np.max(np.ptp(train_xy, axis=0), initial=0.0)) or 1.0
    figure = Figure(figsize=(8, 7), dpi=110)
    axes = figure.add_subplot()
    if dense_points is not None:
        camera_heights = frame.height(np.concatenate([train_centres, virtual_positions]))
        band = points_at_camera_height(frame, dense_points, camera_heights, height_margin)
        if len(band):
            dense_xy = _thin(frame.project(band))
            axes.scatter(dense_xy[:, 0], dense_xy[:, 1], s=0.6, c=GREY, marker="s", linewidths=0, rasterized=True,
                         label=f"dense points at camera height ({len(band)})")
    axes.scatter(virtual_xy[:, 0], virtual_xy[:, 1], s=5, c=RED, linewidths=0,
                 label=f"virtual cameras ({len(virtual_xy)})")
    axes.scatter(train_xy[:, 0], train_xy[:, 1], s=9, c=GREEN, linewidths=0,
                 label=f"training cameras ({len(train_xy)})")
    if test_centres is not None and len(test_centres):
        test_xy = frame.project(test_centres)
        axes.scatter(test_xy[:, 0], test_xy[:, 1], s=9, c=BLUE, linewidths=0, label=f"test cameras ({len(test_xy)})")
    length = 0.04 * float(np.max(np.ptp(np.concatenate([train_xy, virtual_xy]), axis=0), initial=0.0)) or 0.1
    for poses, colour in ((virtual_poses, RED), (np.asarray(train_poses), GREEN), (test_poses, BLUE)):
        if poses is not None and len(poses):
            tails, vectors = heading_arrows(frame, _thin(np.asarray(poses), MAX_HEADINGS), length)
            axes.quiver(tails[:, 0], tails[:, 1], vectors[:, 0], vectors[:, 1], color=colour, angles="xy",
                        scale_units="xy", scale=1, width=0.0025, headwidth=3, headlength=3.5, alpha=0.8)
    axes.set_aspect("equal", adjustable="datalim")
    axes.set_xlabel(f"{frame.labels[0]} ({unit})")
    axes.set_ylabel(f"{frame.labels[1]} ({unit})")
    axes.set_title(title)
    _legend(axes)
    figure.tight_layout()
    return figure_png(figure, path)


def _grid_index(volume: DensityVolume, axis: int, level: float) -> int:
    """Index of the grid slice holding `level` along `axis` (clipped to the grid)."""
    grid = volume.grid
    return int(np.clip(np.floor((level - grid.origin[axis]) / grid.spacing), 0, grid.shape[axis] - 1))


def densest_slice(volume: DensityVolume, axis: int, camera_levels: np.ndarray) -> int:
    """The slice within the cameras' range along `axis` with the most dense cells (nearest the mean on ties)."""
    low, high = (_grid_index(volume, axis, float(f(camera_levels))) for f in (np.min, np.max))
    middle = _grid_index(volume, axis, float(camera_levels.mean()))
    counts = np.bincount(volume.voxel_indices[:, axis], minlength=volume.grid.shape[axis])[low:high + 1]
    candidates = np.flatnonzero(counts == counts.max()) + low
    return int(candidates[np.argmin(np.abs(candidates - middle))])


def plot_density_slice(
    volume: DensityVolume,
    train_poses: np.ndarray,
    virtual_positions: np.ndarray | None = None,
    level: float | None = None,
    title: str = "density volume slice",
    unit: str = "scene units",
    path: str | Path | None = None,
) -> bytes:
    """One slice of the density grid across the grid axis closest to up, as PNG bytes.

    `level` is the slice's coordinate along that axis; None picks, among the slices within
    the training cameras' range along it, the one with the most dense cells (the nearest
    to their mean on ties). Cells at or below t_sigma were not kept and show as empty.
    Training cameras (green) and virtual cameras (red) are drawn projected onto the slice.
    """
    centres = np.asarray(train_poses, dtype=np.float64)[:, :3, 3]
    frame = top_down_frame(train_poses)
    axis = int(np.argmax(np.abs(frame.up)))
    across = [a for a in range(3) if a != axis]
    grid = volume.grid
    index = densest_slice(volume, axis, centres[:, axis]) if level is None else _grid_index(volume, axis, level)
    image = np.zeros((grid.shape[across[0]], grid.shape[across[1]]), dtype=np.float64)
    in_slice = volume.voxel_indices[:, axis] == index
    cells = volume.voxel_indices[in_slice]
    image[cells[:, across[0]], cells[:, across[1]]] = np.log10(1.0 + volume.densities[in_slice])
    lo = grid.origin[across]
    hi = lo + np.asarray(grid.shape)[across] * grid.spacing
    figure = Figure(figsize=(8, 7), dpi=110)
    axes = figure.add_subplot()
    top = float(np.log10(1.0 + volume.densities.max())) if len(volume) else 1.0
    shown = axes.imshow(image.T, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap="Greys",
                        interpolation="nearest", vmin=0.0, vmax=top)
    figure.colorbar(shown, ax=axes, shrink=0.8, label="log10(1 + density per scene unit)")
    if virtual_positions is not None and len(virtual_positions):
        virtual = np.asarray(virtual_positions, dtype=np.float64).reshape(-1, 3)
        axes.scatter(virtual[:, across[0]], virtual[:, across[1]], s=4, c=RED, linewidths=0,
                     label=f"virtual cameras ({len(virtual)})")
    axes.scatter(centres[:, across[0]], centres[:, across[1]], s=8, c=GREEN, linewidths=0,
                 label=f"training cameras ({len(centres)})")
    names = "xyz"
    axes.set_xlabel(f"{names[across[0]]} ({unit})")
    axes.set_ylabel(f"{names[across[1]]} ({unit})")
    slice_level = grid.origin[axis] + (index + 0.5) * grid.spacing
    axes.set_title(f"{title}: {names[axis]} = {slice_level:.3g}, {int(in_slice.sum())} dense cells "
                   f"(t_sigma = {volume.threshold:.3g})")
    _legend(axes)
    figure.tight_layout()
    return figure_png(figure, path)
