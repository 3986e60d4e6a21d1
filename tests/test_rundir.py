"""The run directory's format in one place (issue #23): its scan reads no torch, and what
changes no result is one list, which the config hash, the sweep's directory names and the
cache key all follow."""

from __future__ import annotations

import dataclasses
import pkgutil
import subprocess
import sys

from hydra import compose, initialize_config_dir

import fillsense.formats
import fillsense.reporting
from fillsense.apps.train import config_content, config_hash
from fillsense.formats.inert_keys import (
    DIRNAME_EXCLUDES,
    INGEST_ONLY_KEYS,
    NET_KEY_IGNORES,
    RUN_ONLY_KEYS,
)
from fillsense.ingest import IngestSettings, ingest_settings, parse_data_config
from fillsense.utils.compose import compose_config, data_config
from fillsense.utils.paths import CONF_DIR


def test_the_scan_and_the_report_import_no_torch():
    """A sweep copied off a cluster is scanned and reported where no torch is installed:
    every module of the reporting package and of the formats, and its command line."""
    reporting = sorted(
        f"{package.__name__}.{m.name}"
        for package in (fillsense.reporting, fillsense.formats)
        for m in pkgutil.iter_modules(package.__path__)
    )
    assert len(reporting) >= 13
    heavy = "sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'lightning'))"
    code = (
        "import sys, fillsense.rundir.scan, "
        + ", ".join(reporting)
        + f"; print({heavy}, sorted(m for m in sys.modules if m.startswith('fillsense.apps')))"
        + f"; import fillsense.apps.report; print({heavy})"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    # the library imports no app: the command line is above it
    assert out.stdout.split("\n")[:2] == ["[] []", "[]"], out.stdout


def test_what_changes_no_result_is_one_list():
    # the sweep's directory names leave out the list's keys (conf/train.yaml resolves it)
    overrides = ["threads=3", "store_dir=/elsewhere", "isolate_jobs=false", "seed=4"]
    overrides += ["data.dataset_dir=/data", "data.cache_dir=/cache", "reuse_only=true"]
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", overrides, return_hydra_config=True)
    job = cfg.hydra.job
    assert list(job.config.override_dirname.exclude_keys) == list(DIRNAME_EXCLUDES)
    assert job.override_dirname == "reuse_only=true,seed=4"
    # the config hash leaves out the run-only keys, each a key of the train config
    default = compose_config("train")
    assert set(RUN_ONLY_KEYS) <= set(default) and not set(RUN_ONLY_KEYS) & set(
        config_content(default)
    )
    how = ["threads=3", "store_dir=/elsewhere", "isolate_jobs=false", "reuse_only=true"]
    assert config_hash(compose_config("train", how)) == config_hash(default)
    # the cache key (the settings' fingerprint) leaves out where and how ingestion runs
    fields = {f.name for f in dataclasses.fields(IngestSettings)}
    assert set(INGEST_ONLY_KEYS) <= fields
    here = ingest_settings(parse_data_config(data_config("/a/data", "/a/cache")))
    there = dataclasses.replace(
        here, dataset_dir="/b", cache_dir="/c", workers=7, on_bad_recording="skip"
    )
    assert here.fingerprint() == there.fingerprint()
    assert not set(INGEST_ONLY_KEYS) & set(here.fingerprint())
    # a net's store key leaves out keys of a sense's recipe
    recipe = default.unimodal.tactile
    assert set(NET_KEY_IGNORES) <= set(recipe)


def test_the_papers_figure_is_beside_the_config_it_was_measured_under():
    """Mid fusion's figure is of in-sample stacking: ``stacking.method``, or an older run's
    ``strategy.stacking``."""
    from fillsense.reporting.paper import PAPER, PAPER_CLASSES, PAPER_SENSES, paper_figure

    def paper(flat: dict):
        return paper_figure("mid_fusion", list(PAPER_SENSES), flat, list(PAPER_CLASSES))

    figure = PAPER["mid_fusion"]["figure"]
    assert paper({"stacking.method": "in_sample"}) == figure
    assert paper({"strategy.stacking": "in_sample"}) == figure  # an older run's name
    assert paper({"stacking.method": "cross_fit", "strategy.stacking": "in_sample"}) is None
    assert paper({"stacking.method": "cross_fit"}) is None and paper({}) is None
    assert (
        paper_figure("tactile", ["tactile"], {}, list(PAPER_CLASSES)) == PAPER["tactile"]["figure"]
    )


def test_a_run_older_than_a_key_pools_with_new_runs_of_its_default():
    from fillsense.rundir.scan import variant_keys, variants

    def run(name, seed, **config):
        return {"run_dir": name, "strategy": "sensor_fusion", "seed": seed, "config": config}

    old, new = run("old", 0), run("new", 1, **{"strategy.sense_dropout": 0.0})
    assert variant_keys([old, new]) == {"sensor_fusion": []}
    other = run("other", 0, **{"strategy.sense_dropout": 0.3})  # the same seed: no pooling
    assert variant_keys([old, other]) == {"sensor_fusion": ["strategy.sense_dropout"]}
    assert variants([old, other]) == {
        "old": "strategy.sense_dropout=0.0",
        "other": "strategy.sense_dropout=0.3",
    }


def test_the_old_config_keys_are_one_table_that_both_readers_follow():
    """Each old key of ``formats.legacy_keys`` is read as its new one alike by a command line
    or a run's saved config (``strategies.config.with_aliases``) and by the scan of an old
    run's metrics.json (``rundir.scan.config_value``): the two once mapped 3 and 2 keys."""
    from omegaconf import OmegaConf

    from fillsense.formats.legacy_keys import RENAMED_KEYS, old_names
    from fillsense.rundir.scan import config_value
    from fillsense.strategies.config import with_aliases

    values = {"stacking.method": "in_sample", "stacking.folds": 3, "stacking.evaluate_with": "x"}
    # the data config's old keys are read by its parser (tests/test_box_sources.py)
    renamed = {old: new for old, new in RENAMED_KEYS.items() if not old.startswith("data.")}
    assert set(renamed.values()) == set(values)
    overrides = [f"{old}={values[new]}" for old, new in renamed.items()]
    read = with_aliases(compose_config("train", ["strategy=mid_fusion", *overrides]))
    for old, new in renamed.items():
        assert OmegaConf.select(read, new) == values[new], new
        assert old.removeprefix("strategy.") not in read.strategy
        assert old_names(new) == (old,)
        assert config_value({old: values[new]}, new) == values[new]  # an old run's
        assert config_value({old: "old", new: values[new]}, new) == values[new]


def test_a_sweep_job_s_directory_name_stays_under_the_file_system_s_limit():
    """conf/train.yaml names a sweep job's folder by its overrides; past 200 bytes (four
    selection overrides made 297 characters, and the job failed with 'File name too long')
    the name is cut and a hash of the whole added: the same overrides, the same folder."""
    from omegaconf import OmegaConf

    from fillsense.formats.run_files import JOB_DIRNAME_BYTES, job_dirname
    from fillsense.utils.paths import CONF_DIR

    short = "seed=0,strategy=tactile"
    assert job_dirname(short) == short
    long = ",".join(f"unimodal.{s}.selection.monitor=accuracy" for s in ("tactile", "proprio") * 4)
    other = long.replace("accuracy", "loss", 1)
    name = job_dirname(long)
    assert len(name.encode()) <= JOB_DIRNAME_BYTES and name.startswith(long[:100])
    assert name == job_dirname(long) and name != job_dirname(other)
    assert len(job_dirname("é" * 150).encode()) <= JOB_DIRNAME_BYTES  # cut on a character
    subdir = OmegaConf.load(CONF_DIR / "train.yaml").hydra.sweep._get_node("subdir")._value()
    assert subdir == "${fillsense.job_dirname:${hydra.job.override_dirname}}"
