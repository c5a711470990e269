"""Camera geometry shared by every stage. Conventions:

- cameras are OpenCV: x right, y down, z forward; `cam_from_world` (4,4) maps world points
  to camera points, `K` (3,3) maps camera points to pixels (pixel centres at integer
  coordinates, the top-left pixel's centre is (0,0));
- pyrender / OpenGL cameras look down -z with y up: `world_from_glcam = inv(cam_from_world) @
  GL_FROM_CV`, where GL_FROM_CV = diag(1,-1,-1,1) flips y and z;
- rotations between conversions go through scipy's `Rotation`.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Flips y and z: an OpenCV camera frame seen as an OpenGL one and back (it is its own inverse).
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def check_points(points, name: str = "points", dim: int = 2, finite: bool = True) -> np.ndarray:
    """`points` as a float64 (N, dim) array (an empty input is (0, dim)), else ValueError naming
    `name` and the shape (never reshaped: (N,3) keypoints are not N*3/2 points); with `finite`,
    a NaN or inf coordinate is an error naming the first such point."""
    a = np.asarray(points, np.float64)
    if a.size == 0:
        return a.reshape(0, dim)
    if a.ndim != 2 or a.shape[1] != dim:
        raise ValueError(f"{name} must be finite (N, {dim}) points, got shape {a.shape}")
    if finite and not np.isfinite(a).all():
        i = int(np.flatnonzero(~np.isfinite(a).all(1))[0])
        raise ValueError(f"{name} must be finite (N, {dim}) points: {name}[{i}] = {a[i].tolist()}")
    return a


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """K (3,3) float64."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray, roll_deg: float = 0.0) -> np.ndarray:
    """cam_from_world (4,4) of an OpenCV camera at `eye` looking at `target`, with the image's
    up direction as close to `up` as possible, then rolled by `roll_deg` about the optical axis."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)  # image right = forward x up (y is down)
    if np.linalg.norm(x) < 1e-8:  # looking along `up`: any perpendicular will do
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    R = Rotation.from_euler("z", roll_deg, degrees=True).as_matrix() @ R
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (or similarity) 4x4 transform."""
    return np.linalg.inv(T)


def transform(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points X (..., 3)."""
    return X @ T[:3, :3].T + T[:3, 3]


def project(K: np.ndarray, cam_from_world: np.ndarray, X_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N,2) and camera depths z (N,) of world points X_world (N,3)."""
    Xc = transform(cam_from_world, X_world)
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Xc @ K.T)[..., :2] / z[..., None]
    return uv, z


def unproject(K: np.ndarray, cam_from_world: np.ndarray, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """World points (N,3) of pixels uv (N,2) at camera depths `depth` (N,) (z, not ray length)."""
    uv1 = np.concatenate([uv, np.ones_like(uv[..., :1])], axis=-1)
    Xc = (uv1 @ np.linalg.inv(K).T) * depth[..., None]
    return transform(invert(cam_from_world), Xc)


def pixel_grid(height: int, width: int) -> np.ndarray:
    """uv (H,W,2) float64 of every pixel centre."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([u, v], axis=-1)


def unproject_depth(K: np.ndarray, cam_from_world: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """World points (H,W,3) of a depth map (H,W) (NaN where depth is 0 or not finite)."""
    uv = pixel_grid(*depth.shape)
    X = unproject(K, cam_from_world, uv.reshape(-1, 2), depth.reshape(-1).astype(np.float64))
    X = X.reshape(*depth.shape, 3)
    X[~(np.isfinite(depth) & (depth > 0))] = np.nan
    return X


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """Camera centre (3,) in world coordinates."""
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return -R.T @ t


def optical_axis(cam_from_world: np.ndarray) -> np.ndarray:
    """Viewing direction (3,) in world coordinates (unit)."""
    return cam_from_world[2, :3] / np.linalg.norm(cam_from_world[2, :3])


def optical_axis_angle(cam0_from_world: np.ndarray, cam1_from_world: np.ndarray) -> float:
    """Angle in degrees between the optical axes of two cameras (the paper's baseline angle)."""
    c = float(np.clip(optical_axis(cam0_from_world) @ optical_axis(cam1_from_world), -1.0, 1.0))
    return float(np.degrees(np.arccos(c)))


def relative_pose(cam0_from_world: np.ndarray, cam1_from_world: np.ndarray) -> np.ndarray:
    """cam1_from_cam0 (4,4)."""
    return cam1_from_world @ invert(cam0_from_world)


def rotation_error_deg(R_gt: np.ndarray, R_est: np.ndarray) -> float:
    """Angle in degrees of R_gt^T R_est (Rodrigues); NaN or missing input counts as 180."""
    if R_est is None or not np.all(np.isfinite(R_est)):
        return 180.0
    c = (np.trace(R_gt.T @ R_est) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def random_unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    """n points (n,3) uniform on the unit sphere."""
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (3,3)."""
    return Rotation.random(random_state=rng).as_matrix()


def apply_homography(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N,2) mapped by the 3x3 homography H (x' ~ H x); a point mapped to infinity is
    inf/NaN."""
    points = check_points(points, "points")
    p = np.concatenate([points, np.ones((len(points), 1))], 1) @ np.asarray(H, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / p[:, 2:]
