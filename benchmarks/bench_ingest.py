"""Ingestion speed and memory, each against its baseline in the same run.

    python benchmarks/bench_ingest.py [--dataset DIR] [--out results.json]

- frames/s of used frames through the whole ingestion (1 process) vs a bare loop that only
  JPEG-decodes the same frames (bytes already in memory), each the best of 3 runs;
- the cache key's hash of every byte (``CONTENT_HASH``, xxh3-128) beside SHA-256 (its hash
  until cache format 2) and BLAKE3, and the most one process can reach against that loop with
  each: decode / (decode + hashing), as if nothing else cost anything;
- speed-up with 2 processes;
- both again with the files' digests remembered (every shard rebuilt, as after a change of a
  preprocessing option): the first ingestion's hash of every byte left out;
- a second ingestion of the unchanged dataset (the cache reused) against the first;
- peak RSS of an ingestion process for a dataset and one with 4x longer bags (flat is good).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fillsense.formats import cache_files
from fillsense.utils.compose import data_config

REPO = Path(__file__).resolve().parents[1]
# A shared machine's speed moves within minutes: each time is the best of this many runs, the
# ingestions and the decode loop alternated.
REPEATS = 3


def _cfg(dataset: Path, cache: Path, workers: int) -> dict:
    return data_config(dataset, cache, [f"data.ingest_workers={workers}"])


def _simulate(out: Path, *extra: str) -> Path:
    if not (out / "dataset.json").exists():
        subprocess.run(
            [
                sys.executable,
                "-m",
                "fillsense.simulate",
                "scale=tiny",
                f"out_dir={out}",
                "workers=2",
                f"hydra.run.dir={out}.logs",
                *extra,
            ],
            check=True,
            capture_output=True,
        )
    return out


def _used_frames(cache: Path, dataset: Path, topic: str) -> list[bytes]:
    from fillsense.bags.reader import Bag

    wanted: dict[str, set[int]] = {}
    for r in cache_files.read_index(cache):
        wanted.setdefault(r[cache_files.COL_RECORDING], set()).add(int(r[cache_files.COL_STAMP]))
    frames = []
    for rec, stamps in wanted.items():
        for _, t, _, msg in Bag(dataset / "recordings" / rec).messages([topic]):
            if t in stamps:
                frames.append(bytes(msg.data))
    return frames


def _warm(dataset: Path) -> None:
    """Read every bag once, so that no run is timed against a cold disk cache."""
    for path in (dataset / "recordings").rglob("*.mcap"):
        with open(path, "rb") as f:
            while f.read(1 << 24):
                pass


def _chunked(new: Callable[[], Any]) -> Callable[[Path], str]:
    """A file's hex digest by the hash ``new()`` makes, read as ``file_digest`` reads."""

    def digest(file: Path) -> str:
        h = new()
        buffer = bytearray(1 << 20)
        view = memoryview(buffer)
        with open(file, "rb", buffering=0) as f:
            while n := f.readinto(buffer):
                h.update(view[:n])
        return h.hexdigest()

    return digest


def _hashes() -> dict[str, Callable[[Path], str]]:
    """The candidate content hashes, the cache key's own (``file_digest``) first. BLAKE3 is no
    dependency: measured where installed (``pip install blake3``)."""
    from fillsense.ingest.cache import CONTENT_HASH, file_digest

    hashes = {f"{CONTENT_HASH} (the key's)": file_digest, "SHA-256": _chunked(hashlib.sha256)}
    try:
        import blake3

        # one thread, as the key hashes (a process pool's workers each hash their own files)
        hashes["BLAKE3, one thread"] = _chunked(blake3.blake3)
    except ImportError:
        print("blake3 not installed: BLAKE3 not measured (pip install blake3)", file=sys.stderr)
    return hashes


def _hash_times(dataset: Path) -> dict[str, float]:
    """Seconds to hash every bag of ``dataset`` by each candidate hash (``_hashes``), as the
    first ingestion's key does."""
    times = {}
    files = sorted((dataset / "recordings").rglob("*.mcap"))
    for name, digest in _hashes().items():
        t0 = time.perf_counter()
        for path in files:
            digest(path)
        times[name] = time.perf_counter() - t0
    return times


def _ingest_time(dataset: Path, workers: int) -> tuple[float, float, float, Path]:
    """Seconds of a first ingestion (the files hashed, every shard built), of a second one of
    the unchanged dataset (the cache reused: the files' digests remembered, nothing decoded)
    and of one with the digests remembered and every shard built again (as after a change of
    a preprocessing option), and the cache."""
    from fillsense.ingest import ingest, ingest_settings, parse_data_config

    with tempfile.TemporaryDirectory() as tmp:
        s = ingest_settings(parse_data_config(_cfg(dataset, Path(tmp), workers)))
        t0 = time.perf_counter()
        cache = ingest(s, progress=False)
        dt = time.perf_counter() - t0
        s = ingest_settings(parse_data_config(_cfg(dataset, Path(tmp), workers)))
        t0 = time.perf_counter()
        again = ingest(s, progress=False)
        dt_again = time.perf_counter() - t0
        assert again == cache, (again, cache)  # the same key: the cache was reused
        keep = Path(tempfile.mkdtemp()) / "cache"
        cache.rename(keep)
        for shard in (Path(tmp) / cache_files.SHARDS).glob("*.npz"):
            shard.unlink()  # the remembered digests (file_digests.<hash>.json) stay
        s = ingest_settings(parse_data_config(_cfg(dataset, Path(tmp), workers)))
        t0 = time.perf_counter()
        rebuilt = ingest(s, progress=False)
        dt_known = time.perf_counter() - t0
        assert rebuilt.name == cache.name, (rebuilt, cache)  # the same key, built again
    return dt, dt_again, dt_known, keep


def _peak_rss_mb(dataset: Path) -> float:
    # VmHWM, the process's own peak: ru_maxrss keeps the peak of the process before exec (here
    # this benchmark's, after its ingestions), which hid the ingestion's own peak
    code = (
        "import tempfile;"
        "from fillsense.utils.compose import data_config; from fillsense.ingest import ingest, "
        "ingest_settings, parse_data_config; from pathlib import Path;"
        f"d = data_config(Path('{dataset}'), Path(tempfile.mkdtemp()), ['data.ingest_workers=1']);"
        "ingest(ingest_settings(parse_data_config(d)), progress=False);"
        "print(next(ln.split()[1] for ln in open('/proc/self/status') if ln.startswith('VmHWM')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, check=True, capture_output=True, text=True
    )
    return int(out.stdout.strip().splitlines()[-1]) / 1024  # kB


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", type=Path, default=REPO / "data" / "simulated" / "demo")
    ap.add_argument("--out", type=Path, default=REPO / "outputs" / "bench" / "ingest.json")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    work = Path(tempfile.gettempdir()) / "fillsense-bench"
    dataset = (
        args.dataset if (args.dataset / "manifest.csv").exists() else _simulate(work / "small")
    )
    topic = _cfg(dataset, work, 1)["streams"]["vision"]["topic"]

    rows = []
    hd = _simulate(work / "tiny_1080p", "scale.image_width=1920", "scale.image_height=1080")
    for name, ds in ((f"{dataset.name}", dataset), ("tiny at 1920x1080", hd)):
        _warm(ds)
        cache = _ingest_time(ds, 1)[-1]
        frames = _used_frames(cache, ds, topic)
        one, two, decode, hashing = [], [], [], []
        for _ in range(REPEATS):  # alternated, each figure the best of its repeats
            one.append(_ingest_time(ds, 1)[:3])
            two.append(_ingest_time(ds, 2)[:3])
            t0 = time.perf_counter()
            for buf in frames:
                cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)
            decode.append(time.perf_counter() - t0)
            hashing.append(_hash_times(ds))
        t1, t_again, t1_known = (min(x) for x in zip(*one, strict=True))
        t2, _, t2_known = (min(x) for x in zip(*two, strict=True))
        t_decode = min(decode)
        t_hashes = {h: min(t[h] for t in hashing) for h in hashing[0]}
        t_hash = next(iter(t_hashes.values()))  # the key's
        rows.append(
            {
                "dataset": name,
                "used_frames": len(frames),
                "ingest_fps_1proc": len(frames) / t1,
                "decode_loop_fps": len(frames) / t_decode,
                "ratio_vs_decode": t_decode / t1,
                "hash_s": t_hashes,
                # one process hashes and decodes in turn: its ratio cannot pass this (by the
                # key's hash; by each candidate's)
                "ratio_ceiling_1proc": t_decode / (t_decode + t_hash),
                "ratio_ceiling_1proc_by_hash": {
                    h: t_decode / (t_decode + t) for h, t in t_hashes.items()
                },
                "ingest_fps_2proc": len(frames) / t2,
                "speedup_2proc": t1 / t2,
                # the digests remembered: decoding without the first ingestion's hashing
                "ingest_fps_1proc_known": len(frames) / t1_known,
                "ratio_vs_decode_known": t_decode / t1_known,
                "ingest_fps_2proc_known": len(frames) / t2_known,
                "speedup_2proc_known": t1_known / t2_known,
                "reingest_unchanged_s": t_again,
                "first_ingest_s": t1,
                "reingest_ratio": t_again / t1,
            }
        )

    small = _simulate(work / "rss_small")
    large = _simulate(work / "rss_large4", "scale.move_s=[52.0,54.0]")
    sizes = [
        sum(p.stat().st_size for p in (d / "recordings").rglob("*.mcap")) / 14 / 2**20
        for d in (small, large)
    ]
    rss = [_peak_rss_mb(small), _peak_rss_mb(large)]

    res = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores (affinity "
        f"{len(os.sched_getaffinity(0))})",
        "throughput": rows,
        "bag_mb": sizes,
        "peak_rss_mb": rss,
        "rss_ratio_larger_bags": rss[1] / rss[0],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(f"{'ingestion benchmark':<52}{'value':>10}{'baseline':>10}{'ratio':>8}")
    for r in rows:
        print(
            f"{'used frames/s, 1 proc vs JPEG decode, ' + r['dataset']:<52}"
            f"{r['ingest_fps_1proc']:>10.0f}{r['decode_loop_fps']:>10.0f}"
            f"{r['ratio_vs_decode']:>8.2f}"
        )
        t_decode = r["used_frames"] / r["decode_loop_fps"]
        for h, t in r["hash_s"].items():
            print(
                f"{f'1 proc ceiling: decode s vs + {h} s, ' + r['dataset']:<52}"
                f"{t_decode:>10.2f}{t_decode + t:>10.2f}"
                f"{r['ratio_ceiling_1proc_by_hash'][h]:>8.2f}"
            )
        print(
            f"{'used frames/s, 2 procs vs 1, ' + r['dataset']:<52}"
            f"{r['ingest_fps_2proc']:>10.0f}{r['ingest_fps_1proc']:>10.0f}"
            f"{r['speedup_2proc']:>8.2f}"
        )
        print(
            f"{'same, the digests known, ' + r['dataset']:<52}"
            f"{r['ingest_fps_1proc_known']:>10.0f}{r['decode_loop_fps']:>10.0f}"
            f"{r['ratio_vs_decode_known']:>8.2f}"
        )
        print(
            f"{'2 procs vs 1, the digests known, ' + r['dataset']:<52}"
            f"{r['ingest_fps_2proc_known']:>10.0f}{r['ingest_fps_1proc_known']:>10.0f}"
            f"{r['speedup_2proc_known']:>8.2f}"
        )
        print(
            f"{'s, re-ingest unchanged vs first ingest, ' + r['dataset']:<52}"
            f"{r['reingest_unchanged_s']:>10.2f}{r['first_ingest_s']:>10.2f}"
            f"{r['reingest_ratio']:>8.3f}"
        )
    print(
        f"{f'peak RSS MB, bags {sizes[1]:.1f} MB vs {sizes[0]:.1f} MB':<52}"
        f"{rss[1]:>10.0f}{rss[0]:>10.0f}{res['rss_ratio_larger_bags']:>8.2f}"
    )
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
