"""The sample cache: per-recording shards keyed by the recording's content and every
preprocessing option, assembled into memory-mappable arrays and an index table. Everything is
written under a temporary name and renamed into place, so an interrupted ingestion never
leaves a cache that looks complete."""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import xxhash
from tqdm import tqdm

from fillsense import __version__
from fillsense.bags.reader import BagReadError, MissingTopics, recording_name
from fillsense.formats import cache_files
from fillsense.formats.cache_files import INDEX_COLUMNS, META, SHARDS, array_file, stamp_column
from fillsense.ingest.annotations import AnnotationError, Boxes
from fillsense.ingest.box_sources import dataset_boxes
from fillsense.ingest.config import IngestSettings
from fillsense.ingest.recording import IngestError, ingest_recording, missing_topics_error
from fillsense.utils.atomic import file_lock, write_text
from fillsense.utils.hashing import json_digest
from fillsense.utils.pools import WorkerDied, process_pool

log = logging.getLogger(__name__)
# 2: the content key of a recording's files is xxh3-128 of their bytes (SHA-256 until 1)
CACHE_FORMAT = 2
# The hash of every byte of every recording file in the cache key (``file_digest``): xxh3-128,
# 128 bits of a non-cryptographic hash. The key tells a recording's content from another's
# (a re-copied, re-recorded or damaged bag), never against an adversary who forges a
# collision. Measured beside SHA-256 and BLAKE3 by benchmarks/bench_ingest.py on the demo's
# 1.4 GB (2-core EPYC, 2026-12-24, best of 3, docs/benchmarks.md): SHA-256 1.78 s, BLAKE3 (one
# thread) 0.81 s, xxh3-128 0.28 s, reading alone 0.21 s; SHA-256 cost one process as much as
# its JPEG decoding. xxhash's wheels cover CPython 3.10-3.12 on x86-64 and aarch64 (BLAKE3's
# newest has none for 3.10, which ROS 2 Humble runs).
CONTENT_HASH = "xxh3-128"
# What the format before this one was, in the line that says why a cache is rebuilt
FORMAT_CHANGES = {2: f"the content key is now {CONTENT_HASH} of every byte"}


@dataclass(frozen=True)
class RecordingJob:
    recording: str
    path: Path
    label: str
    row: dict[str, str]
    shard: Path
    size: int = 0  # bytes in its files: the pool takes the largest first


class FileDigests:
    """Content digests (``CONTENT_HASH``) of the recordings' files, so that a cache key depends
    on what the files hold, never on where they lie or when they were written: a copy of a
    dataset in another folder, with new modification times, has the same key. Each file is
    hashed once; the digest is remembered in ``<cache_dir>/shards/file_digests.<hash>.json``
    against the file's path, size, modification and change times and inode, and read again
    only when one of them changes. The file is named by its hash: the SHA-256 digests of
    format 1 (``file_digests.json``) are never served as another hash's."""

    NAME = f"file_digests.{CONTENT_HASH}.json"

    def __init__(self, cache_dir: Path) -> None:
        self.path = cache_dir / self.NAME
        try:
            self.known: dict[str, list] = json.loads(self.path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            self.known = {}
        self.changed = False

    def digest(self, file: Path) -> str:
        if (known := self._remembered(file)) is not None:
            return known
        return self._remember(file, file_digest(file))

    def prefetch(self, files: list[Path], threads: int) -> None:
        """Hash, ``threads`` at a time, the files whose digest is not remembered (the reads
        release the GIL; the digests are those ``digest`` computes one by one)."""
        if threads < 2:
            return
        todo = [f for f in files if self._remembered(f) is None]
        with ThreadPoolExecutor(threads) as pool:
            for file, digest in zip(todo, pool.map(file_digest, todo), strict=True):
                self._remember(file, digest)

    @staticmethod
    def _stamp(file: Path) -> list[int]:
        st = file.stat()
        # ctime too: a rewrite that restores the modification time still changes it
        return [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]

    def _remember(self, file: Path, digest: str) -> str:
        self.known[str(file.resolve())] = [*self._stamp(file), digest]
        self.changed = True
        return digest

    def _remembered(self, file: Path) -> str | None:
        entry = self.known.get(str(file.resolve()))
        return entry[-1] if entry is not None and entry[:-1] == self._stamp(file) else None

    def save(self) -> None:
        if self.changed:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            write_text(self.path, json.dumps(self.known, indent=0, sort_keys=True))
            self.changed = False


_HASH_CHUNK = 1 << 20  # bytes read at a time into one buffer


def file_digest(file: Path) -> str:
    """The hex ``CONTENT_HASH`` (xxh3-128) of ``file``'s bytes: what the cache key holds of
    each file. Read in chunks into one buffer (no ``hashlib.file_digest``: new in Python 3.11,
    and ROS 2 Humble runs 3.10)."""
    digest = xxhash.xxh3_128()
    buffer = bytearray(_HASH_CHUNK)
    view = memoryview(buffer)
    with open(file, "rb", buffering=0) as f:
        while n := f.readinto(buffer):
            digest.update(view[:n])
    return digest.hexdigest()


def _files(path: Path) -> list[Path]:
    return [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())


def _file_key(path: Path, digests: FileDigests) -> list:
    """The recording's files by name, size and content digest (no path, no time)."""
    return [[p.name, p.stat().st_size, digests.digest(p)] for p in _files(path)]


def read_manifest(dataset: Path, class_names: tuple[str, ...]) -> dict[str, dict[str, str]]:
    path = dataset / "manifest.csv"
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except FileNotFoundError:
        raise IngestError(f"{path}: no manifest (one row per recording with its label)") from None
    if not rows or "recording" not in rows[0] or "label" not in rows[0]:
        raise IngestError(f"{path}: needs at least the columns recording,label")
    out = {}
    for i, r in enumerate(rows, start=2):
        if r["label"] not in class_names:
            raise IngestError(
                f"{path}:{i}: recording {r['recording']} has label "
                f"{r['label']!r}, not one of data.class_names {list(class_names)}"
            )
        out[r["recording"]] = r
    return out


def find_recordings(dataset: Path) -> dict[str, Path]:
    rec_dir = dataset / "recordings"
    if not rec_dir.is_dir():
        raise IngestError(
            f"{dataset}: no recordings/ folder (expected recordings/<id>/ bag "
            "folders or recordings/<id>.mcap)"
        )
    found = {}
    for p in sorted(rec_dir.iterdir()):
        if p.name.startswith("."):
            continue
        if p.is_dir() or p.suffix == ".mcap":
            found[recording_name(p)] = p
    return found


def plan(s: IngestSettings) -> tuple[list[RecordingJob], dict[str, Boxes]]:
    """One job per recording (its shard named by the recording's content and the settings),
    and each camera's box source (``box_sources.dataset_boxes``)."""
    dataset = s.dataset_dir
    if not dataset.is_dir():
        raise IngestError(
            f"data.dataset_dir {dataset} does not exist (simulate one with "
            "`python -m fillsense.simulate`, or point it at your dataset)"
        )
    manifest = read_manifest(dataset, s.class_names)
    recordings = find_recordings(dataset)
    if unlisted := sorted(set(recordings) - set(manifest)):
        raise IngestError(
            f"{dataset / 'manifest.csv'}: no row for recording(s) {unlisted}; "
            "add them with their label, or move them out of recordings/"
        )
    if absent := sorted(set(manifest) - set(recordings)):
        raise IngestError(
            f"{dataset / 'manifest.csv'} lists {absent}, which are not in {dataset / 'recordings'}"
        )
    try:
        boxes = dataset_boxes(s)
    except AnnotationError as e:
        raise IngestError(str(e)) from None
    settings_key = json_digest([CACHE_FORMAT, s.fingerprint()])
    digests = FileDigests(s.cache_dir / SHARDS)  # beside the per-recording shards
    digests.prefetch([f for path in recordings.values() for f in _files(path)], s.workers)
    jobs = []
    for rec, path in recordings.items():
        row = manifest[rec]
        files = _file_key(path, digests)
        key = json_digest([settings_key, rec, row, files, _boxes_key(boxes, rec)])
        shard = s.cache_dir / SHARDS / f"{rec}-{key[:16]}.npz"
        size = sum(size for _, size, _ in files)
        jobs.append(RecordingJob(rec, path, row["label"], row, shard, size))
    digests.save()
    return jobs, boxes


def _boxes_key(boxes: dict[str, Boxes], recording: str) -> Any:
    """The recording's boxes in its shard's key: none, one camera's digest (as it was when
    vision was the one camera), or every camera's."""
    if len(boxes) <= 1:
        return next(iter(boxes.values())).digest(recording) if boxes else None
    return {m: b.digest(recording) for m, b in boxes.items()}


def cache_key(s: IngestSettings) -> str:
    """The key of the cache ``ingest(s)`` builds or finds, ``s.cache_dir / key`` (with every
    recording: one left out as bad under ``on_bad_recording=skip`` gives another key)."""
    return _assembled_key(s, plan(s)[0], {})


def _assembled_key(s: IngestSettings, kept: list[RecordingJob], skipped: dict[str, str]) -> str:
    """The assembled cache's key: its shards, and the recordings left out as bad."""
    names: list[Any] = [j.shard.name for j in kept]
    if skipped:
        names.append({"skipped": sorted(skipped)})
    return json_digest([json_digest([CACHE_FORMAT, s.fingerprint()]), names])[:16]


def _build_shard(job: RecordingJob, boxes: dict[str, Boxes], s: IngestSettings) -> dict:
    import cv2

    cv2.setNumThreads(1)
    try:
        arrays, stats = ingest_recording(job.path, job.recording, job.row, boxes, s)
    except MissingTopics as e:
        raise missing_topics_error(e, job.path, s) from None
    except BagReadError as e:
        raise IngestError(str(e)) from None
    tmp = job.shard.with_name(f".{job.shard.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays, stats=np.array(json.dumps(stats)))
    os.replace(tmp, job.shard)
    return stats


def _shard_length(path: Path) -> int:
    with np.load(path) as z:
        return len(z["lead_ns"])


def _load_shard(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "stats"}
        return arrays, json.loads(str(z["stats"]))


def ingest(s: IngestSettings, progress: bool = True) -> Path:
    """Build (or reuse) the cache for ``s``; returns its directory."""
    jobs, boxes = plan(s)
    key = _assembled_key(s, jobs, {})
    final = s.cache_dir / key
    if (final / META).exists():
        log.info("cache %s is up to date", final)
        return final
    _say_why_rebuilt(s, final)
    (s.cache_dir / SHARDS).mkdir(parents=True, exist_ok=True)
    # Concurrent sweep jobs that need this cache build it once: the others wait here.
    with file_lock(s.cache_dir / SHARDS / f".{key}.lock"):
        if (final / META).exists():
            log.info("cache %s is up to date (built by another process)", final)
            return final
        return _build(jobs, boxes, s, final, key, progress)


def _say_why_rebuilt(s: IngestSettings, final: Path) -> None:
    """A line for each cache of another format (``meta.json``'s ``format``) of the same
    recordings folder and settings in ``s.cache_dir``: why ``final`` is built though a cache
    of this data was there (the format is in the key, so an old cache is never reused)."""
    settings = json.loads(json.dumps(s.fingerprint(), default=str))  # as meta.json holds them
    for meta_file in sorted(s.cache_dir.glob("*/meta.json")):
        try:
            meta = json.loads(meta_file.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        old = meta.get("format")
        if old == CACHE_FORMAT or meta.get("dataset_dir") != str(s.dataset_dir):
            continue
        if meta.get("settings") != settings:
            continue
        log.warning(
            "cache format %s → %s (%s): rebuilding %s as %s",
            old,
            CACHE_FORMAT,
            FORMAT_CHANGES.get(CACHE_FORMAT, "another cache layout"),
            meta_file.parent.name,
            final.name,
        )


def _build(
    jobs: list[RecordingJob],
    boxes: dict[str, Boxes],
    s: IngestSettings,
    final: Path,
    key: str,
    progress: bool,
) -> Path:
    todo = [j for j in jobs if not j.shard.exists()]
    started = time.perf_counter()
    errors = _run(todo, boxes, s, progress) if todo else {}
    bad = {rec: str(e) for rec, e in errors.items()}
    if bad:
        listed = _problems(errors, len(jobs))
        if s.on_bad_recording == "fail" or len(bad) == len(jobs):
            # the advice fits the cause: a data config that does not fit the bags is fixed;
            # only bags that cannot be read are re-copied
            config = [e.config for e in errors.values()]
            advice = [
                *(["fix the data config as said above"] if any(config) else []),
                *(["re-copy or remove the other bags"] if any(config) and not all(config) else []),
                *(["re-copy or remove them"] if not any(config) else []),
            ]
            raise IngestError(
                f"{len(bad)} of {len(jobs)} recordings of {s.dataset_dir} cannot be ingested:\n"
                f"{listed}\n{'; '.join(advice)}"
                + (
                    ", or set data.on_bad_recording=skip to leave them out"
                    if len(bad) < len(jobs)
                    else " (no recording could be ingested)"
                )
            )
        log.warning(
            "left out %d bad recording(s) (data.on_bad_recording=skip):\n%s", len(bad), listed
        )
        jobs = [j for j in jobs if j.recording not in bad]
        key = _assembled_key(s, jobs, bad)
        final = s.cache_dir / key
        if (final / META).exists():
            log.info("cache %s is up to date", final)
            return final
    stats = _assemble(jobs, s, final, key, bad)
    log.info(
        "ingested %d recordings (%d built) into %s in %.1f s: %d samples",
        len(jobs),
        len(todo) - len(bad),
        final,
        time.perf_counter() - started,
        stats["samples"],
    )
    return final


def _problems(errors: dict[str, IngestError], total: int) -> str:
    """One line per distinct problem: a problem of the data config's, the same for every
    recording it hits, once, with how many it hit; a bag's own problem per bag."""
    hit: dict[str, list[str]] = {}
    for rec, e in sorted(errors.items()):
        hit.setdefault(e.problem or f"{rec}: {e}", []).append(rec)
    lines = []
    for problem, recs in hit.items():
        if errors[recs[0]].problem is None:
            lines.append(f"  {problem}")
            continue
        named = ", ".join(recs[:3]) + (", ..." if len(recs) > 3 else "")
        lines.append(f"  {len(recs)} of {total} recordings ({named}): {problem}")
    return "\n".join(lines)


def _run(
    todo: list[RecordingJob], boxes: dict[str, Boxes], s: IngestSettings, progress: bool
) -> dict[str, IngestError]:
    """Build the shards of ``todo``; returns the bad recordings with their errors (all of
    them: one bad recording does not stop the others)."""
    bar = tqdm(
        total=len(todo),
        desc="ingesting",
        unit="rec",
        disable=True if not progress else None,  # None: only on a terminal, never in a log
        dynamic_ncols=True,
    )
    bad: dict[str, IngestError] = {}

    def build(job: RecordingJob, result: Callable[[], dict]) -> None:
        try:
            _report(job, result())
        except IngestError as e:
            bad[job.recording] = e
        except WorkerDied as e:
            raise IngestError(
                f"a worker process died while ingesting {job.path} or another recording of "
                f"{s.dataset_dir} ({e}): killed for memory, or a crash in a decoder; no cache "
                "was written. data.ingest_workers=1 ingests in this process, one recording "
                "at a time, with the least memory"
            ) from None
        bar.update()

    try:
        workers = min(s.workers, len(todo))
        if workers == 1:
            for j in todo:
                build(j, partial(_build_shard, j, boxes, s))
            return bad
        # the largest recordings first, so that the workers finish together (no long one
        # left alone at the end); the results are assembled in the recordings' order
        queue = deque(sorted(todo, key=lambda j: -j.size))
        lock = threading.RLock()  # a future already done runs its callback at once
        running: list[tuple[RecordingJob, Future]] = []
        # This process builds shards too, from the start: where the workers are not forked
        # (process_pool), each takes 0.3-0.5 s to start
        with process_pool(workers - 1) as pool:

            def feed(_: Future | None = None) -> None:  # a worker's next job, as one ends
                with lock:
                    if queue:
                        job = queue.popleft()
                        fut = pool.submit(_build_shard, job, boxes, s)
                        running.append((job, fut))
                        fut.add_done_callback(feed)

            def finished(wait: bool) -> None:  # the workers' shards, reported as they end
                with lock:
                    done = [wait or f.done() for _, f in running]  # once: futures move on
                    ready = [r for r, d in zip(running, done, strict=True) if d]
                    running[:] = [r for r, d in zip(running, done, strict=True) if not d]
                for j, f in ready:
                    build(j, f.result)

            for _ in range(2 * (workers - 1)):  # two each: no worker waits for its next
                feed()
            while True:
                with lock:
                    job = queue.popleft() if queue else None
                if job is None:
                    break
                build(job, partial(_build_shard, job, boxes, s))
                finished(wait=False)
            finished(wait=True)  # the queue is empty: nothing is submitted after this
        return bad
    finally:
        bar.close()


def _report(job: RecordingJob, stats: dict) -> None:
    dropped = ", ".join(f"{k} {v}" for k, v in stats["dropped"].items()) or "none"
    log.info(
        "%s: kept %d of %d lead samples (dropped: %s)",
        job.recording,
        stats["kept"],
        stats["lead"],
        dropped,
    )


def _assemble(
    jobs: list[RecordingJob], s: IngestSettings, final: Path, key: str, skipped: dict[str, str]
) -> dict:
    tmp = s.cache_dir / f".{key}.{os.getpid()}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    files = ExitStack()
    try:
        # the sizes first, then one shard at a time: never every shard in memory at once
        n = sum(_shard_length(j.shard) for j in jobs)
        first, _ = _load_shard(jobs[0].shard)
        dims = {m: first[m].shape[1:] for m in s.modalities}
        del first
        dtypes = {m: np.uint8 if s.sense_type(m) == "image" else np.float32 for m in s.modalities}
        out = {}
        for m in s.modalities:
            # numpy writes the .npy header; the arrays are then appended by plain writes, not
            # through the map, whose written pages would all count in this process's memory
            header = np.lib.format.open_memmap(
                tmp / array_file(m), mode="w+", dtype=dtypes[m], shape=(n, *dims[m])
            )
            offset = header.offset
            del header
            out[m] = files.enter_context(open(tmp / array_file(m), "r+b"))  # noqa: SIM115
            out[m].seek(offset)
        rows, per_rec, pos = [], {}, 0
        label_index = {c: i for i, c in enumerate(s.class_names)}
        for job in jobs:
            arrays, stats = _load_shard(job.shard)
            k = len(arrays["lead_ns"])
            for m in s.modalities:
                if arrays[m].shape[1:] != dims[m]:
                    raise IngestError(
                        f"{job.recording}: {m} has shape {arrays[m].shape[1:]}, "
                        f"other recordings {dims[m]}"
                    )
                out[m].write(np.ascontiguousarray(arrays[m], dtype=dtypes[m]).data)
            for i in range(k):
                rows.append(
                    [
                        pos + i,
                        job.recording,
                        int(arrays["lead_ns"][i]),
                        job.label,
                        label_index[job.label],
                        *[int(arrays[f"stamp_{m}"][i]) for m in s.modalities],
                    ]
                )
            per_rec[job.recording] = stats
            pos += k
        files.close()
        with open(tmp / cache_files.INDEX, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow([*INDEX_COLUMNS, *[stamp_column(m) for m in s.modalities]])
            w.writerows(rows)
        meta = {
            "key": key,
            "format": CACHE_FORMAT,
            "fillsense_version": __version__,
            "samples": n,
            "class_names": list(s.class_names),
            "modalities": list(s.modalities),
            "dims": {m: list(d) for m, d in dims.items()},
            "dataset_dir": str(s.dataset_dir),
            "settings": s.fingerprint(),
            "recordings": per_rec,
            # bad recordings left out (data.on_bad_recording=skip), with their errors
            "skipped": skipped,
        }
        (tmp / META).write_text(json.dumps(meta, indent=1, default=str))
        try:
            os.replace(tmp, final)
        except OSError:
            if not (final / META).exists():  # another process finished first: fine
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        files.close()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return meta
