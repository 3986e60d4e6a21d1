"""The cache key's content hash (xxh3-128 of every byte, cache format 2): an old cache is
rebuilt with a line saying why, an old hash's remembered digests are never served as the new
one's, and a cache of the same recordings under another key gives the same run."""

from __future__ import annotations

import hashlib
import json
import logging

import pytest

from conftest import data_config, train_config
from fillsense.apps.train import run
from fillsense.data import datamodule
from fillsense.ingest import cache, ingest, ingest_settings, parse_data_config


def _sha256(file) -> str:
    return hashlib.sha256(file.read_bytes()).hexdigest()


def _as_format_1(monkeypatch) -> None:
    """Ingestion as cache format 1 built it: SHA-256 digests, remembered in
    ``file_digests.json``."""
    monkeypatch.setattr(cache, "CACHE_FORMAT", 1)
    monkeypatch.setattr(cache, "file_digest", _sha256)
    monkeypatch.setattr(cache.FileDigests, "NAME", "file_digests.json")


def test_a_cache_of_format_1_is_rebuilt_saying_why(tiny_dataset, tmp_path, monkeypatch, caplog):
    settings = ingest_settings(parse_data_config(data_config(tiny_dataset, tmp_path / "cache")))
    with monkeypatch.context() as m:
        _as_format_1(m)
        old = ingest(settings, progress=False)
    old_digests = json.loads((tmp_path / "cache" / "shards" / "file_digests.json").read_text())
    assert {len(entry[-1]) for entry in old_digests.values()} == {64}  # SHA-256
    with caplog.at_level(logging.INFO, logger="fillsense.ingest.cache"):
        new = ingest(settings, progress=False)
    assert new != old and json.loads((new / "meta.json").read_text())["format"] == 2
    assert (
        f"cache format 1 → 2 (the content key is now xxh3-128 of every byte): rebuilding "
        f"{old.name} as {new.name}"
    ) in caplog.text
    # the new digests, remembered under the hash's name: none of SHA-256's served as xxh3's
    name = cache.FileDigests.NAME
    assert name == "file_digests.xxh3-128.json"
    digests = json.loads((tmp_path / "cache" / "shards" / name).read_text())
    assert digests.keys() == old_digests.keys()
    assert {len(entry[-1]) for entry in digests.values()} == {32}  # 128 bits
    for file, entry in digests.items():
        assert entry[-1] == cache.file_digest(type(new)(file))
    # the cache is found again, without a word of rebuilding
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="fillsense.ingest.cache"):
        assert ingest(settings, progress=False) == new
    assert "rebuilding" not in caplog.text


@pytest.mark.parametrize("strategy", ["tactile", "vision"])
def test_another_content_key_gives_the_same_run(tiny_dataset, tmp_path, monkeypatch, strategy):
    """Two caches of the same recordings whose keys differ (format 1's SHA-256, format 2's
    xxh3-128): the same splits, seeds, normalisation and so the same metrics and predictions
    (a camera's normalisation drawn from some of its training images, as at the demo's size;
    a seed or a draw that follows the cache key fails this)."""
    monkeypatch.setattr(datamodule, "NORM_IMAGES", 40)
    tiny = {"dataset_dir": str(tiny_dataset), "cache_dir": str(tmp_path / "cache")}
    results, keys = [], []
    for fmt in (1, 2):
        with monkeypatch.context() as m:
            if fmt == 1:
                _as_format_1(m)
            out = tmp_path / f"format{fmt}"
            metrics = run(train_config(tiny, tmp_path / f"store{fmt}", strategy), out)
        keys.append(json.loads((out / "split.json").read_text())["cache"])
        drop = ("config", "config_hash")
        metrics = {k: v for k, v in metrics.items() if k not in drop}
        results.append((metrics, (out / "predictions.csv").read_text()))
    assert keys[0] != keys[1]
    assert results[0][1] == results[1][1]  # predictions.csv, byte for byte
    assert json.dumps(results[0][0], sort_keys=True) == json.dumps(results[1][0], sort_keys=True)
