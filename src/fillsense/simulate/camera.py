"""The robot's head camera: a fish-eye lens in OpenCV's fisheye model."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, kw_only=True)
class FisheyeCamera:
    """A fish-eye camera in OpenCV's ``cv2.fisheye`` model.

    The angle ``theta`` between a ray and the optical axis maps to the image radius
    ``f * theta_d`` with ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 +
    k4 theta^8)``. ``f`` puts the horizontal half field of view on the image's left and right
    edges; the principal point is the image centre, pixels are square.

    World frame: metres, x forward from the robot base, y to its left, z up. Camera frame:
    z along the look direction, x right and y down in the image (world up is image up).
    Pixel ``(u, v)`` is the centre of column ``u``, row ``v``, as in OpenCV.
    """

    # every setting from conf/simulate.yaml's camera: (no second set of defaults here)
    width: int
    height: int
    hfov_deg: float
    position: Vec3
    look_at: Vec3
    distortion: tuple[float, float, float, float]
    rotation: np.ndarray = field(init=False, repr=False, compare=False)  # world -> camera
    focal: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # Configs hand over lists; tuples keep the camera hashable (renderers cache by it).
        for name in ("position", "look_at", "distortion"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        forward = np.subtract(self.look_at, self.position, dtype=float)
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, (0.0, 0.0, 1.0))
        if np.linalg.norm(right) < 1e-9:
            raise ValueError("the camera must not look straight up or down")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        object.__setattr__(self, "rotation", np.stack([right, down, forward]))
        half_fov = np.radians(self.hfov_deg) / 2
        object.__setattr__(self, "focal", self.width / 2 / float(self._distort(half_fov)))

    @property
    def center(self) -> tuple[float, float]:
        return (self.width - 1) / 2, (self.height - 1) / 2

    @property
    def camera_matrix(self) -> np.ndarray:
        cx, cy = self.center
        return np.array([[self.focal, 0.0, cx], [0.0, self.focal, cy], [0.0, 0.0, 1.0]])

    @property
    def rvec(self) -> np.ndarray:
        """Rodrigues vector of the world-to-camera rotation (for ``cv2.fisheye``)."""
        return cv2.Rodrigues(self.rotation)[0]

    @property
    def tvec(self) -> np.ndarray:
        return -self.rotation @ np.asarray(self.position, float)

    def _distort(self, theta: np.ndarray | float) -> np.ndarray:
        k1, k2, k3, k4 = self.distortion
        t2 = np.square(theta)
        return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixel coordinates (N, 2) and whether each is in front.

        For points in front this equals ``cv2.fisheye.projectPoints``. Points beside or
        behind the camera use ``theta = atan2(rho, z)`` beyond 90 degrees, so a polygon that
        leaves the field of view still projects to a connected, far-away outline.
        """
        pc = (np.asarray(points, float).reshape(-1, 3) - self.position) @ self.rotation.T
        rho = np.hypot(pc[:, 0], pc[:, 1])
        theta = np.arctan2(rho, pc[:, 2])
        # rho == 0 only on the axis, where x = y = 0 and any finite scale gives the centre.
        scale = self.focal * self._distort(theta) / np.maximum(rho, 1e-12)
        cx, cy = self.center
        uv = np.stack([pc[:, 0] * scale + cx, pc[:, 1] * scale + cy], axis=1)
        return uv, pc[:, 2] > 1e-9

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) -> unit viewing directions (N, 3) in the world frame."""
        cx, cy = self.center
        m = (np.asarray(uv, float).reshape(-1, 2) - (cx, cy)) / self.focal
        theta_d = np.hypot(m[:, 0], m[:, 1])
        k1, k2, k3, k4 = self.distortion
        theta = theta_d.copy()
        for _ in range(10):  # Newton on the distortion polynomial; mild lenses need 2-3
            t2 = theta * theta
            slope = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            step = (self._distort(theta) - theta_d) / slope
            theta -= step
            if np.abs(step).max(initial=0.0) < 1e-12:
                break
        sin_over = np.sin(theta) / np.maximum(theta_d, 1e-12)
        dirs = np.stack([m[:, 0] * sin_over, m[:, 1] * sin_over, np.cos(theta)], axis=1)
        return dirs @ self.rotation
