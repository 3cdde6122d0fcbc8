"""Cameras and poses: intrinsics, OpenCV camera-to-world poses, rotations and rays."""

from lens_core.cameras.intrinsics import Distortion, Intrinsics
from lens_core.cameras.normalization import SceneNormalization
from lens_core.cameras.poses import (
    camera_centres,
    check_poses,
    invert_pose,
    look_at,
    make_pose,
    opencv_to_opengl,
    opengl_to_opencv,
    perturb_poses,
    perturb_rotations,
)
from lens_core.cameras.rays import RayBundle, camera_rays
from lens_core.cameras.rotations import (
    euler_xyz_to_matrix,
    matrix_to_euler_xyz,
    matrix_to_quaternion,
    quaternion_angle_deg,
    quaternion_to_matrix,
    rotation_angle_deg,
)

__all__ = [
    "Distortion",
    "Intrinsics",
    "RayBundle",
    "SceneNormalization",
    "camera_centres",
    "camera_rays",
    "check_poses",
    "euler_xyz_to_matrix",
    "invert_pose",
    "look_at",
    "make_pose",
    "matrix_to_euler_xyz",
    "matrix_to_quaternion",
    "opencv_to_opengl",
    "opengl_to_opencv",
    "perturb_poses",
    "perturb_rotations",
    "quaternion_angle_deg",
    "quaternion_to_matrix",
    "rotation_angle_deg",
]
