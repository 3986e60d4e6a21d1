"""COCO container boxes per recording and header stamp, interpolated between annotated
frames: the simulator's, or a CVAT / Label Studio export of frames from export_frames."""

from __future__ import annotations

import hashlib
import json
import re
from collections import defaultdict
from pathlib import Path

import numpy as np


class AnnotationError(ValueError):
    """An annotations file that cannot be used; names the file and the entry."""


_FILE_NAME = re.compile(r"(?:.*/)?(?P<rec>[^/]+)/(?P<stamp>\d+)\.(?:jpe?g|png)$")


class Boxes:
    """Boxes of one dataset: ``lookup(recording, stamp_ns)`` -> (x, y, w, h) or None."""

    def __init__(
        self,
        by_recording: dict[str, tuple[np.ndarray, np.ndarray]],
        sizes: dict[str, tuple[int, int]],
    ) -> None:
        self._by = by_recording
        self.sizes = sizes  # recording -> (width, height) of its annotated frames

    def frame_size(self, recording: str) -> tuple[int, int]:
        """(width, height) of the frames the recording's boxes were drawn on."""
        return self.sizes[recording]

    @classmethod
    def load(cls, path: Path) -> Boxes:
        try:
            coco = json.loads(Path(path).read_text())
            images = {im["id"]: im for im in coco["images"]}
            anns = coco["annotations"]
        except FileNotFoundError:
            raise AnnotationError(
                f"{path}: no annotations file (COCO boxes of the container "
                "are needed for vision; see fillsense.export_frames)"
            ) from None
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise AnnotationError(f"{path}: not a COCO file ({type(e).__name__}: {e})") from None
        rows: dict[str, list] = defaultdict(list)
        sizes: dict[str, tuple[int, int]] = {}
        for a in anns:
            im = images.get(a.get("image_id"))
            if im is None:
                raise AnnotationError(
                    f"{path}: annotation {a.get('id')} names image "
                    f"{a.get('image_id')}, which is not listed"
                )
            rec, stamp = cls._identify(im, path)
            rows[rec].append((stamp, *[float(v) for v in a["bbox"]]))
            sizes[rec] = (int(im["width"]), int(im["height"]))
        by = {}
        for rec, r in rows.items():
            arr = np.array(sorted(r))
            by[rec] = (arr[:, 0].astype(np.int64), arr[:, 1:])
        return cls(by, sizes)

    @staticmethod
    def _identify(im: dict, path: Path) -> tuple[str, int]:
        if "recording" in im and "stamp_ns" in im:
            return str(im["recording"]), int(im["stamp_ns"])
        m = _FILE_NAME.match(str(im.get("file_name", "")))
        if not m:
            raise AnnotationError(
                f"{path}: image {im.get('id')} has neither recording/stamp_ns fields nor a "
                f"file_name like <recording>/<stamp_ns>.jpg (got {im.get('file_name')!r})"
            )
        return m["rec"], int(m["stamp"])

    def digest(self, recording: str) -> str | None:
        """Content hash of one recording's boxes (part of its cache key)."""
        if recording not in self._by:
            return None
        stamps, boxes = self._by[recording]
        return hashlib.sha256(stamps.tobytes() + boxes.tobytes()).hexdigest()

    def recordings(self) -> set[str]:
        return set(self._by)

    def union(self, recordings) -> tuple[float, float, float, float]:
        """(x, y, w, h): the smallest box that holds every box of ``recordings`` (a fixed box
        for a camera that does not move: the union of the training lifts' boxes)."""
        chosen = [self._by[r][1] for r in sorted(set(recordings)) if r in self._by]
        if not chosen:
            raise AnnotationError(f"no boxes of recordings {sorted(recordings)[:3]}...")
        b = np.concatenate(chosen)
        x0, y0 = b[:, 0].min(), b[:, 1].min()
        x1, y1 = (b[:, 0] + b[:, 2]).max(), (b[:, 1] + b[:, 3]).max()
        return float(x0), float(y0), float(x1 - x0), float(y1 - y0)

    def own(self, recording: str, stamp_ns: int, tolerance_ns: float = 1000.0):
        """The box drawn on this very frame (the causal rules' box: nothing interpolated
        towards a later annotation), or None. ``tolerance_ns``: a file's stamps may have
        passed through a float on the way (256 ns apart near today's epoch)."""
        if recording not in self._by:
            return None
        stamps, boxes = self._by[recording]
        i = int(np.searchsorted(stamps, stamp_ns))
        near = [j for j in (i - 1, i) if 0 <= j < len(stamps)]
        best = min(near, key=lambda j: abs(int(stamps[j]) - stamp_ns), default=None)
        if best is None or abs(int(stamps[best]) - stamp_ns) > tolerance_ns:
            return None
        return tuple(boxes[best])

    def lookup(self, recording: str, stamp_ns: int, tolerance_ns: float):
        """The box at ``stamp_ns``: exact, or linear between the annotated frames around it
        when both lie within ``tolerance_ns``; None otherwise."""
        if recording not in self._by:
            return None
        stamps, boxes = self._by[recording]
        i = int(np.searchsorted(stamps, stamp_ns))
        if i < len(stamps) and stamps[i] == stamp_ns:
            return tuple(boxes[i])
        if i == 0 or i == len(stamps):
            return None
        t0, t1 = stamps[i - 1], stamps[i]
        if stamp_ns - t0 > tolerance_ns or t1 - stamp_ns > tolerance_ns:
            return None
        w = (stamp_ns - t0) / (t1 - t0)
        return tuple((1 - w) * boxes[i - 1] + w * boxes[i])


class FixedBox:
    """The container stands at a known spot: one box for every frame. ``size``: the frames'
    (width, height); None: each frame's own (its header says it)."""

    def __init__(self, box: list[float], size: tuple[int, int] | None = None) -> None:
        self.box = tuple(float(v) for v in box)
        self.size = None if size is None else (int(size[0]), int(size[1]))

    def digest(self, recording: str) -> None:
        """Nothing beyond the settings (which key the cache): the box is one for all."""
        return None

    def lookup(self, recording: str, stamp_ns: int, tolerance_ns: float):
        return self.box

    def own(self, recording: str, stamp_ns: int) -> tuple[float, ...]:
        return self.box

    def frame_size(self, recording: str) -> tuple[int, int] | None:
        return self.size
