"""Camera messages to the network's input: decode (at reduced size when the crop allows),
square crop around the container box, colour inversion, resize. Training and prediction use
this one path: reduced-size JPEG decoding gives slightly different pixels than full decoding."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
_REDUCED = {
    1: cv2.IMREAD_COLOR,
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}
_RAW = {"rgb8": (3, cv2.COLOR_RGB2BGR), "bgr8": (3, None), "mono8": (1, cv2.COLOR_GRAY2BGR)}


class ImageError(ValueError):
    """An image message that cannot be decoded; the message says which and why."""


def decode(msg: Any, reduce: int = 1) -> tuple[np.ndarray, int]:
    """BGR uint8 image and the factor it was reduced by (1 for raw images)."""
    if hasattr(msg, "format"):  # CompressedImage
        buf = np.frombuffer(bytes(msg.data), np.uint8)
        img = cv2.imdecode(buf, _REDUCED[reduce])
        if img is None:
            raise ImageError(f"cannot decode a {msg.format!r} CompressedImage of {len(buf)} B")
        return img, reduce
    enc = msg.encoding
    if enc not in _RAW:
        raise ImageError(f"Image encoding {enc!r} is not supported; use one of {sorted(_RAW)}")
    channels, conv = _RAW[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if data.size < h * step:
        raise ImageError(f"Image data has {data.size} B, expected {h * step} ({h} x {step})")
    img = data[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    return (cv2.cvtColor(img, conv) if conv is not None else img.copy()), 1


def image_size(msg: Any) -> tuple[int, int] | None:
    """(width, height) without decoding pixels where the message says it (raw images)."""
    if hasattr(msg, "format"):
        return None
    return int(msg.width), int(msg.height)


def square_crop(
    box: tuple[float, float, float, float], width: int, height: int, margin: float
) -> tuple[int, int, int]:
    """(x0, y0, side) of a square around a COCO box, widened by ``margin`` on each side and
    shifted (not shrunk) to stay inside the image, unless it is larger than the image."""
    x, y, w, h = box
    side = int(round(max(w, h) * (1 + 2 * margin)))
    side = max(1, min(side, width, height))
    cx, cy = x + w / 2, y + h / 2
    x0 = int(round(min(max(cx - side / 2, 0), width - side)))
    y0 = int(round(min(max(cy - side / 2, 0), height - side)))
    return x0, y0, side


def reduction_for(side: int, out_size: int, compressed: bool) -> int:
    """The largest JPEG decode reduction that still leaves the crop at least out_size wide."""
    if not compressed:
        return 1
    return max([r for r in _REDUCED if side / r >= out_size] or [1])


def preprocess(
    msg: Any,
    box: tuple[float, float, float, float],
    frame_size: tuple[int, int],
    *,
    out_size: int,
    margin: float,
    invert: bool,
) -> np.ndarray:
    """RGB uint8 (out_size, out_size, 3) network input from one camera message."""
    width, height = frame_size
    x0, y0, side = square_crop(box, width, height, margin)
    img, r = decode(msg, reduction_for(side, out_size, hasattr(msg, "format")))
    if img.shape[1] * r < width - r or img.shape[0] * r < height - r:
        raise ImageError(
            f"frame is {img.shape[1] * r}x{img.shape[0] * r}, the annotations say {width}x{height}"
        )
    crop = img[y0 // r : (y0 + side) // r, x0 // r : (x0 + side) // r]
    out = cv2.resize(crop, (out_size, out_size), interpolation=cv2.INTER_AREA)
    if invert:
        out = 255 - out
    return cv2.cvtColor(out, cv2.COLOR_BGR2RGB)
