"""Cameras, poses and (un)projection.

Conventions (the hloc contract, see docs/design.md):
- a camera is a COLMAP-style dict ``{"model", "width", "height", "params"}`` with models
  ``SIMPLE_PINHOLE`` (f, cx, cy) or ``PINHOLE`` (fx, fy, cx, cy), principal point in
  COLMAP's convention (the top-left corner of the image is (0, 0));
- 2D points are in hloc's convention (the centre of the top-left pixel is (0, 0)), so a
  point projects to ``K @ X - 0.5``;
- a pose is a 4 x 4 ``cam_from_world`` matrix (x_cam = R x_world + t).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


def make_camera(width: int, height: int, fx: float, fy: float | None = None,
                cx: float | None = None, cy: float | None = None) -> dict:
    """A pinhole camera dict; principal point defaults to the image centre."""
    cx = width / 2 if cx is None else cx
    cy = height / 2 if cy is None else cy
    if fy is None or np.isclose(fx, fy):
        return {"model": "SIMPLE_PINHOLE", "width": int(width), "height": int(height),
                "params": [float(fx), float(cx), float(cy)]}
    return {"model": "PINHOLE", "width": int(width), "height": int(height),
            "params": [float(fx), float(fy), float(cx), float(cy)]}


def camera_matrix(camera: dict) -> np.ndarray:
    """3 x 3 intrinsics K (COLMAP principal point convention)."""
    model, p = camera["model"], list(camera["params"])
    if model == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    elif model == "PINHOLE":
        fx, fy, cx, cy = p[:4]
    else:
        raise ValueError(f"Camera model {model!r} is not supported (expected one of {SUPPORTED_MODELS}).")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)


def scale_camera(camera: dict, scale_x: float, scale_y: float | None = None) -> dict:
    """Camera of the image resized by (scale_x, scale_y) (pixel corners stay aligned)."""
    scale_y = scale_x if scale_y is None else scale_y
    K = camera_matrix(camera)
    return make_camera(round(camera["width"] * scale_x), round(camera["height"] * scale_y),
                       K[0, 0] * scale_x, K[1, 1] * scale_y, K[0, 2] * scale_x, K[1, 2] * scale_y)


def pose_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4 x 4 matrix from R (3 x 3) and t (3)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4 x 4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    return pose_matrix(R.T, -R.T @ t)


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """World position (3) of the camera centre."""
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return -R.T @ t


def view_distance(centers: np.ndarray, axes: np.ndarray, center: np.ndarray, axis: np.ndarray,
                  angle_weight: float) -> np.ndarray:
    """How far views are from a view, to rank them: ``|c - c_view| + angle_weight (1 - cos)`` of the optical axes.

    centers, axes: (M, 3) camera centres and optical axes (unit) in the world; center, axis: (3,) the view's.
    Returns (M,), in metres plus ``angle_weight`` metres per unit of (1 - cos).
    """
    return np.linalg.norm(centers - center, axis=1) + angle_weight * (1 - axes @ axis)


def qvec_to_rotmat(qvec) -> np.ndarray:
    """Rotation matrix from a (w, x, y, z) quaternion."""
    w, x, y, z = np.asarray(qvec, dtype=np.float64)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) quaternion with w >= 0 from a rotation matrix."""
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4 x 4 transform to points (..., 3)."""
    return points @ T[:3, :3].T + T[:3, 3]


def project(points_world: np.ndarray, camera: dict, cam_from_world: np.ndarray):
    """Project world points (N, 3) -> 2D in hloc's convention (N, 2) and depth (N)."""
    p_cam = transform_points(cam_from_world, points_world)
    depth = p_cam[:, 2]
    uvw = p_cam @ camera_matrix(camera).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3] - 0.5
    return uv, depth


def reprojection_inliers(cam_from_world: np.ndarray, points2d: np.ndarray, points3d: np.ndarray, camera: dict,
                         max_error: float, chunk: int = 1 << 16) -> np.ndarray:
    """(N,) bool: the world points (N, 3) in front of the camera that project less than max_error px from their
    points2d (N, 2), hloc's convention. Batched: cam_from_world (K, 4, 4) gives (K, N), each row what the pose
    alone gives (the same operations per pose, bit for bit; ``chunk`` projected points at a time, which keeps
    the temporaries in cache: larger chunks were slower here).

    The one definition of a PnP inlier outside pycolmap: scoring of hypotheses and PR's shared counts use it.
    """
    T = np.asarray(cam_from_world, dtype=np.float64)
    if T.ndim == 2:
        return reprojection_inliers(T[None], points2d, points3d, camera, max_error, chunk)[0]
    K_t = camera_matrix(camera).T  # a transposed view, as project() multiplies by
    out = np.empty((len(T), len(points3d)), bool)
    step = max(1, chunk // max(1, len(points3d)))
    for k in range(0, len(T), step):
        Tk = T[k:k + step]
        p_cam = points3d @ Tk[:, :3, :3].transpose(0, 2, 1) + Tk[:, None, :3, 3]  # (k, N, 3), as transform_points
        uvw = p_cam @ K_t
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[..., :2] / uvw[..., 2:3] - 0.5
            out[k:k + step] = (p_cam[..., 2] > 0) & (np.linalg.norm(uv - points2d, axis=-1) < max_error)
    return out


def pixel_rays(camera: dict, uv: np.ndarray) -> np.ndarray:
    """Unit ray directions in the camera frame (N, 3) through 2D points (N, 2), hloc convention."""
    K_inv = np.linalg.inv(camera_matrix(camera))
    homog = np.concatenate([uv + 0.5, np.ones_like(uv[:, :1])], 1)
    rays = homog @ K_inv.T
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def pose_error(cam_from_world_est: np.ndarray, cam_from_world_gt: np.ndarray):
    """Position error (m, between camera centres) and rotation error (degrees)."""
    dt = np.linalg.norm(camera_center(cam_from_world_est) - camera_center(cam_from_world_gt))
    R_rel = cam_from_world_est[:3, :3] @ cam_from_world_gt[:3, :3].T
    cos = np.clip((np.trace(R_rel) - 1) / 2, -1.0, 1.0)
    return float(dt), float(np.degrees(np.arccos(cos)))


def look_at_rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """cam_from_world rotation of a camera in a z-up world.

    yaw 0 looks along +x, yaw 90 along +y (counter-clockwise seen from above); positive
    pitch looks up. Camera axes: x right, y down, z forward (OpenCV / COLMAP).
    """
    yaw, pitch = np.radians(yaw_deg), np.radians(pitch_deg)
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(forward, right)
    return np.stack([right, down, forward], 0)
