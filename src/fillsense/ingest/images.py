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


class FrameSizeError(ValueError):
    """A frame of another size than its box source says (a CameraInfo's): an error, never a
    dropped frame, since every box of the camera would be off."""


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


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def header_size(msg: Any) -> tuple[int, int] | None:
    """(width, height) of any image message from its header: a raw image's fields, a PNG's
    IHDR or a JPEG's start-of-frame marker, without decoding a pixel (None: neither found)."""
    if (size := image_size(msg)) is not None:
        return size
    data = bytes(msg.data[:65536]) if len(msg.data) > 65536 else bytes(msg.data)
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _SOF:
            width, height = data[i + 7 : i + 9], data[i + 5 : i + 7]
            return int.from_bytes(width, "big"), int.from_bytes(height, "big")
        if 0xD0 <= marker <= 0xD9 or marker == 0x01:  # markers without a length
            i += 2
            continue
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return None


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
    size_from: str | None = None,
) -> np.ndarray:
    """RGB uint8 (out_size, out_size, 3) network input from one camera message.
    ``size_from``: what says the frame is ``frame_size`` (a CameraInfo): a frame of another
    size is a FrameSizeError, where otherwise only a smaller one is an ImageError."""
    width, height = frame_size
    x0, y0, side = square_crop(box, width, height, margin)
    img, r = decode(msg, reduction_for(side, out_size, hasattr(msg, "format")))
    # a reduced decode is the full size / r, rounded either way (JPEG's up, others' down)
    if size_from and (abs(img.shape[1] * r - width) >= r or abs(img.shape[0] * r - height) >= r):
        raise FrameSizeError(
            f"a frame is {img.shape[1] * r}x{img.shape[0] * r}"
            + (" (to a factor of decoding)" if r > 1 else "")
            + f", {size_from} says {width}x{height}"
        )
    if img.shape[1] * r < width - r or img.shape[0] * r < height - r:
        raise ImageError(
            f"frame is {img.shape[1] * r}x{img.shape[0] * r}, the annotations say {width}x{height}"
        )
    crop = img[y0 // r : (y0 + side) // r, x0 // r : (x0 + side) // r]
    out = cv2.resize(crop, (out_size, out_size), interpolation=cv2.INTER_AREA)
    if invert:
        out = 255 - out
    return cv2.cvtColor(out, cv2.COLOR_BGR2RGB)
