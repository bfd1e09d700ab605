"""Camera maths: intrinsics, drone/camera poses, projection and back-projection.

The one place for camera geometry; the renderer, the dataset writer, localisation and
mapping all use it.

Conventions (docs/DESIGN and ../shared/DESIGN.md):
- World frame: x east, y north, z up. Body frame of the drone: x forward, y left, z up.
- Camera frame: OpenCV (x right, y down, z forward). The camera looks straight down
  from the drone body; the top of the image points along the drone's forward axis.
- Continuous image coordinates follow COCO: pixel (u, v) (column, row) covers
  [u, u + 1) x [v, v + 1), so its centre is (u + 0.5, v + 0.5). Open3D's
  ``create_rays_pinhole`` casts the ray of pixel (u, v) through K^-1 [u + 0.5, v + 0.5, 1],
  so ``project`` returns exactly these continuous coordinates and ``backproject`` uses
  the pixel centres.
- Depth is z-depth [m] in the camera frame, 0 = no return.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uavguide.angles import wrap_angle

# Challenge camera: 640x480, HFOV 60 deg -> fx = fy = 554.25, cx = 320.5, cy = 240.5.
DEFAULT_WIDTH = 640
DEFAULT_HEIGHT = 480
DEFAULT_HFOV_DEG = 60.0

# Camera axes expressed in the drone body frame (columns: x_cam, y_cam, z_cam).
# Image right = body -y (drone's right), image down = body -x (backwards), optical axis = body -z.
R_BODY_FROM_CAM = np.array(
    [
        [0.0, -1.0, 0.0],
        [-1.0, 0.0, 0.0],
        [0.0, 0.0, -1.0],
    ]
)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels."""

    width: int
    height: int
    fx: float  # [px]
    fy: float  # [px]
    cx: float  # [px], continuous image coordinate of the principal point
    cy: float  # [px]

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the standard name
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_rad(self) -> float:
        return 2.0 * math.atan(self.width / (2.0 * self.fx))

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same field of view at another resolution."""
        return intrinsics_for(width, height, math.degrees(self.hfov_rad))

    def to_list(self) -> list[list[float]]:
        return self.K.tolist()

    @staticmethod
    def from_K(K, width: int, height: int) -> Intrinsics:  # noqa: N802,N803
        K = np.asarray(K, dtype=float).reshape(3, 3)
        return Intrinsics(int(width), int(height), K[0, 0], K[1, 1], K[0, 2], K[1, 2])


def intrinsics_for(
    width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT, hfov_deg: float = DEFAULT_HFOV_DEG
) -> Intrinsics:
    """Square-pixel intrinsics with the given horizontal field of view.

    Gazebo's convention, which the challenge camera uses: cx = (W + 1) / 2, so 640x480 at
    60 deg gives fx = fy = 554.256, cx = 320.5, cy = 240.5.
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"camera size must be positive, got {width}x{height}")
    if not 1.0 < hfov_deg < 179.0:
        raise ValueError(f"hfov_deg must be in (1, 179), got {hfov_deg}")
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return Intrinsics(width, height, f, f, (width + 1) / 2.0, (height + 1) / 2.0)


@dataclass(frozen=True)
class Pose:
    """Drone body pose in the world: position [m] and roll, pitch, yaw [rad] (ZYX)."""

    x: float
    y: float
    z: float
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z, self.roll, self.pitch, self.yaw])

    @staticmethod
    def from_array(a) -> Pose:
        a = [float(v) for v in a]
        if len(a) != 6:
            raise ValueError(f"a pose has 6 values (x, y, z, roll, pitch, yaw), got {len(a)}")
        return Pose(*a)


def window_intrinsics(window, K: np.ndarray, W: int, H: int):
    """((u0, v0, w, h), K of that window: principal point shifted by (u0, v0)) for a window
    of a W x H image; ValueError unless it is four integers inside the image."""
    try:
        u0, v0, w, h = (int(x) for x in window)
    except (TypeError, ValueError):
        raise ValueError(f"window must be (u0, v0, w, h) [px], got {window!r}") from None
    if w <= 0 or h <= 0 or u0 < 0 or v0 < 0 or u0 + w > W or v0 + h > H:
        raise ValueError(f"window {(u0, v0, w, h)} must lie inside the {W}x{H} image")
    K_w = np.array(K, dtype=float)
    K_w[0, 2] -= u0
    K_w[1, 2] -= v0
    return (u0, v0, w, h), K_w


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R_world_from_body = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def world_from_camera(pose: Pose) -> np.ndarray:
    """4x4 transform taking camera-frame points to the world frame."""
    T = np.eye(4)
    T[:3, :3] = rotation_rpy(pose.roll, pose.pitch, pose.yaw) @ R_BODY_FROM_CAM
    T[:3, 3] = (pose.x, pose.y, pose.z)
    return T


def camera_from_world(pose: Pose) -> np.ndarray:
    """4x4 extrinsic (world -> camera), as Open3D's ``create_rays_pinhole`` expects."""
    return invert_transform(world_from_camera(pose))


def invert_transform(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ t
    return Ti


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points of shape (..., 3)."""
    p = np.asarray(points, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def project(points_world: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray):
    """World points (..., 3) -> continuous image coordinates (..., 2) and z-depth (...,).

    Points behind the camera get z <= 0; callers decide what to do with them.
    """
    pc = transform_points(T_cam_world, points_world)
    z = pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[..., 0] / z + K[0, 2]
        v = K[1, 1] * pc[..., 1] / z + K[1, 2]
    return np.stack([u, v], axis=-1), z


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame directions (H, W, 3) with z = 1 through every pixel centre."""
    u = np.arange(width, dtype=np.float64) + 0.5
    v = np.arange(height, dtype=np.float64) + 0.5
    uu, vv = np.meshgrid(u, v)
    x = (uu - K[0, 2]) / K[0, 0]
    y = (vv - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth image (H, W) [m] -> camera-frame points (H, W, 3); pixels keep their order.

    Pixels with no return (depth 0) give the point (0, 0, 0).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    h, w = depth.shape
    return (pixel_rays(K, w, h) * depth[..., None]).astype(np.float32)


def pixel_to_camera(u, v, z, K: np.ndarray) -> np.ndarray:
    """Continuous image coordinates (u, v) with z-depth [m] -> camera-frame points (..., 3)."""
    u, v, z = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float), np.asarray(z, float))
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def pixel_to_world(u, v, z, K: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """Continuous image coordinates with z-depth -> world points (..., 3)."""
    return transform_points(T_world_cam, pixel_to_camera(u, v, z, K))


def image_heading(yaw_world: float, T_cam_world: np.ndarray) -> float:
    """Direction [rad] in the image of a horizontal world direction ``yaw_world``.

    Image angle convention: atan2(-dv, du), i.e. counter-clockwise from image right
    with image up positive, in (-pi, pi]. For a nadir camera with drone yaw psi, a car
    with yaw psi points to image up (pi / 2).
    """
    d_world = np.array([math.cos(yaw_world), math.sin(yaw_world), 0.0])
    d_cam = T_cam_world[:3, :3] @ d_world
    return wrap_angle(math.atan2(-d_cam[1], d_cam[0]))


def world_heading(angle_image: float, T_world_cam: np.ndarray) -> float:
    """Inverse of ``image_heading`` for a nadir-looking camera: image angle -> world yaw."""
    d_cam = np.array([math.cos(angle_image), -math.sin(angle_image), 0.0])
    d_world = T_world_cam[:3, :3] @ d_cam
    return wrap_angle(math.atan2(d_world[1], d_world[0]))
