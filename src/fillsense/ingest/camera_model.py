"""A camera's model from its sensor_msgs/CameraInfo: points in the optical frame (z along
the optical axis, x right, y down) to pixels, by the message's ``distortion_model``:

- ``equidistant``: the fish-eye (Kannala-Brandt) model of OpenCV's ``cv2.fisheye``,
  D = k1..k4: theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8);
- ``plumb_bob`` (D = k1, k2, p1, p2, k3) and ``rational_polynomial`` (D = k1, k2, p1, p2,
  k3, k4, k5, k6): the radial and tangential model of ``cv2.projectPoints``.

The formulas are written out (numpy, many points at once); tests/test_box_sources.py holds
them to OpenCV's own functions."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

MODELS = ("equidistant", "plumb_bob", "rational_polynomial")


class CameraModelError(ValueError):
    """A CameraInfo that cannot be used; names the topic and the field."""


@dataclass(frozen=True)
class CameraModel:
    width: int
    height: int
    k: np.ndarray  # (3, 3) intrinsics
    d: np.ndarray  # the distortion coefficients, as the model has them
    model: str
    frame_id: str

    @classmethod
    def from_message(cls, msg: Any, topic: str) -> CameraModel:
        model = msg.distortion_model or "plumb_bob"  # an empty model with no D: a pinhole
        d = np.asarray(msg.d, float)
        if model not in MODELS:
            raise CameraModelError(
                f"{topic}: distortion_model {model!r} is not supported; one of {list(MODELS)}"
            )
        need = {"equidistant": 4, "plumb_bob": 5, "rational_polynomial": 8}[model]
        if len(d) > need or (model == "equidistant" and 0 < len(d) < need):
            raise CameraModelError(f"{topic}: {model} takes {need} coefficients in d, got {len(d)}")
        if msg.binning_x > 1 or msg.binning_y > 1 or msg.roi.width or msg.roi.height:
            raise CameraModelError(
                f"{topic}: binning and a region of interest are not supported (binning "
                f"{msg.binning_x}x{msg.binning_y}, roi {msg.roi.width}x{msg.roi.height})"
            )
        k = np.asarray(msg.k, float).reshape(3, 3)
        if k[0, 0] <= 0 or k[1, 1] <= 0:
            raise CameraModelError(f"{topic}: k has no focal length (fx {k[0, 0]}, fy {k[1, 1]})")
        return cls(
            int(msg.width),
            int(msg.height),
            k,
            np.r_[d, np.zeros(need - len(d))],
            model,
            str(msg.header.frame_id),
        )

    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels (n, 2) of points (n, 3) in the optical frame, each in front of the camera
        (z > 0: the caller drops the others)."""
        pts = np.asarray(points, float)
        a, b = pts[:, 0] / pts[:, 2], pts[:, 1] / pts[:, 2]
        r2 = a * a + b * b
        d = self.d
        if self.model == "equidistant":
            r = np.sqrt(r2)
            theta = np.arctan(r)
            t2 = theta * theta
            theta_d = theta * (1 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))
            scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)
            x, y = a * scale, b * scale
        else:
            k1, k2, p1, p2, k3 = d[:5]
            k4, k5, k6 = d[5:8] if len(d) == 8 else (0.0, 0.0, 0.0)
            radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
            x = a * radial + 2 * p1 * a * b + p2 * (r2 + 2 * a * a)
            y = b * radial + p1 * (r2 + 2 * b * b) + 2 * p2 * a * b
        k = self.k
        return np.c_[k[0, 0] * x + k[0, 1] * y + k[0, 2], k[1, 1] * y + k[1, 2]]
