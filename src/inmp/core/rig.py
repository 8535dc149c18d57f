"""The camera rig of the embedded world: 6 pinhole cameras mounted like nuScenes'.

Frames: the ego frame has its origin at the ego's centre on the ground, x forward, y left,
z up. A camera frame is OpenCV's: x right, y down, z forward (the optical axis). ``cam_to_ego``
maps homogeneous camera-frame points to the ego frame; ``intrinsics`` map camera-frame points
to pixels, ``[u, v, 1] ~ K @ p_cam``, for an image of ``height x width``. Pixel coordinates
are continuous with pixel column k spanning [k, k+1) (so u = width / 2 is the image centre and
resizing scales K exactly); the rasteriser shifts by half a pixel for OpenCV's centre convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inmp.core.sample import CAMERA_NAMES

# nuScenes-like mounting: (yaw deg counter-clockwise from ego +x, horizontal FOV deg,
# x, y position in the ego frame, m). The back camera is the wide one, as in nuScenes.
_NUSCENES_MOUNTS = {
    "CAM_FRONT": (0.0, 70.0, 1.6, 0.0),
    "CAM_FRONT_LEFT": (55.0, 70.0, 1.4, 0.5),
    "CAM_FRONT_RIGHT": (-55.0, 70.0, 1.4, -0.5),
    "CAM_BACK": (180.0, 110.0, -1.9, 0.0),
    "CAM_BACK_LEFT": (110.0, 70.0, -0.9, 0.6),
    "CAM_BACK_RIGHT": (-110.0, 70.0, -0.9, -0.6),
}
MOUNT_HEIGHT = 1.5


def yaw_camera_to_ego(yaw: float, position: np.ndarray) -> np.ndarray:
    """4x4 OpenCV-camera -> ego transform of a level camera looking along ``yaw`` (rad).

    Columns of the rotation are the camera axes in the ego frame: x (right) =
    (sin yaw, -cos yaw, 0), y (down) = (0, 0, -1), z (forward) = (cos yaw, sin yaw, 0).
    """
    c, s = np.cos(yaw), np.sin(yaw)
    t = np.eye(4)
    t[:3, :3] = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
    t[:3, 3] = position
    return t


def pinhole_intrinsics(hfov_deg: float, height: int, width: int) -> np.ndarray:
    """3x3 K with square pixels, principal point at the image centre, horizontal FOV given."""
    f = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


@dataclass
class CameraRig:
    """C pinhole cameras rigidly mounted on the ego.

    names: [C] camera names (inmp.core.sample.CAMERA_NAMES order for the nuScenes-like rig).
    intrinsics: [C, 3, 3] float64 K for images of (height, width).
    cam_to_ego: [C, 4, 4] float64 OpenCV camera frame -> ego frame.
    """

    names: tuple[str, ...]
    intrinsics: np.ndarray
    cam_to_ego: np.ndarray
    height: int
    width: int

    def __post_init__(self) -> None:
        c = len(self.names)
        if self.intrinsics.shape != (c, 3, 3):
            raise ValueError(
                f"CameraRig.intrinsics must be [{c}, 3, 3], got {self.intrinsics.shape}"
            )
        if self.cam_to_ego.shape != (c, 4, 4):
            raise ValueError(
                f"CameraRig.cam_to_ego must be [{c}, 4, 4], got {self.cam_to_ego.shape}"
            )
        if self.height <= 0 or self.width <= 0:
            raise ValueError(
                f"CameraRig image size must be positive, got {self.height}x{self.width}"
            )

    @classmethod
    def nuscenes_like(cls, height: int = 128, width: int = 352) -> "CameraRig":
        """6 level cameras at 1.5 m, yaws 0, +-55, 180, +-110 deg, FOV 70 deg (back 110)."""
        ks, ts = [], []
        for name in CAMERA_NAMES:
            yaw, fov, x, y = _NUSCENES_MOUNTS[name]
            ks.append(pinhole_intrinsics(fov, height, width))
            ts.append(yaw_camera_to_ego(np.deg2rad(yaw), np.array([x, y, MOUNT_HEIGHT])))
        return cls(tuple(CAMERA_NAMES), np.stack(ks), np.stack(ts), height, width)

    @property
    def num_cameras(self) -> int:
        return len(self.names)

    def rescaled(self, height: int, width: int) -> "CameraRig":
        """The same rig for images resized to (height, width): K's first two rows scale."""
        sx, sy = width / self.width, height / self.height
        k = self.intrinsics.copy()
        k[:, 0, :] *= sx
        k[:, 1, :] *= sy
        k[:, 2, :] = [0.0, 0.0, 1.0]
        return CameraRig(self.names, k, self.cam_to_ego.copy(), height, width)

    def ego_to_cam(self) -> np.ndarray:
        """[C, 4, 4] inverse of cam_to_ego (rigid, so R^T and -R^T t)."""
        r = self.cam_to_ego[:, :3, :3]
        t = self.cam_to_ego[:, :3, 3]
        out = np.tile(np.eye(4), (self.num_cameras, 1, 1))
        out[:, :3, :3] = np.transpose(r, (0, 2, 1))
        out[:, :3, 3] = -np.einsum("cji,cj->ci", r, t)
        return out

    def project(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project ego-frame points [P, 3] into every camera.

        Returns uv [C, P, 2] pixels (undefined where depth <= 0) and depth [C, P] (camera z).
        """
        e2c = self.ego_to_cam()
        p_cam = np.einsum("cij,pj->cpi", e2c[:, :3, :3], points_ego) + e2c[:, None, :3, 3]
        depth = p_cam[..., 2]
        pix = np.einsum("cij,cpj->cpi", self.intrinsics, p_cam)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = pix[..., :2] / pix[..., 2:3]
        return uv, depth

    def visible(self, points_ego: np.ndarray, near: float = 0.1) -> np.ndarray:
        """[C, P] bool: the point is in front of the camera and inside its image."""
        uv, depth = self.project(points_ego)
        inside = (uv[..., 0] >= 0) & (uv[..., 0] < self.width) & (uv[..., 1] >= 0)
        return inside & (uv[..., 1] < self.height) & (depth > near)
