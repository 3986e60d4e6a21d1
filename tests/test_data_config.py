"""The data config: one parser, every key required, unknown keys refused, errors naming the
key; the same object for ingestion, the DataModule, inspect and export_frames."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from conftest import data_config
from fillsense.data import build_datamodule
from fillsense.ingest import (
    DataConfigError,
    ImageStream,
    VectorStream,
    ingest_settings,
    parse_data_config,
)
from fillsense.utils.compose import load_data_config
from fillsense.utils.paths import CONF_DIR

SECTIONS = ("held", "sync", "preprocess", "split")


@pytest.fixture(scope="module")
def shipped() -> dict:
    return data_config("/nowhere/dataset", "/nowhere/cache")


def _keys(cfg: dict) -> list[tuple[str, ...]]:
    """Every key the parser requires, as a path: the top level, each section's and the
    camera stream's."""
    paths = [(k,) for k in cfg if k != "_target_"]
    paths += [(s, k) for s in SECTIONS for k in cfg[s]]
    paths += [("streams", "vision", k) for k in cfg["streams"]["vision"] if k != "type"]
    return paths


def _without(cfg: dict, path: tuple[str, ...]) -> dict:
    out = copy.deepcopy(cfg)
    node = out
    for k in path[:-1]:
        node = node[k]
    del node[path[-1]]
    return out


def test_the_shipped_config_parses_into_typed_sections(shipped):
    cfg = parse_data_config(shipped)
    assert cfg.modalities == ("vision", "tactile", "proprio")
    assert isinstance(cfg.streams["vision"], ImageStream)
    assert cfg.streams["vision"].every_nth == 10 and cfg.images == ("vision",)
    assert (
        isinstance(cfg.streams["tactile"], VectorStream) and cfg.sense_type("tactile") == "vector"
    )
    assert cfg.held.method == "force" and cfg.held.smooth_s == 0.1
    assert cfg.ingest_workers == 2 and cfg.split.method == "recording"
    assert [t.name for t in cfg.topics()] == ["vision", "tactile", "proprio"]
    with pytest.raises(AttributeError):
        cfg.seed = 3  # frozen


# keys added after runs were trained: a default, so that an older run's config still parses
LATER_KEYS = {("causal",): False, ("split", "fold_seed"): 0}


def test_every_key_is_required_and_named(shipped):
    paths = _keys(shipped)
    assert len(paths) > 30
    for path in paths:
        if tuple(path) in LATER_KEYS:
            parsed = parse_data_config(_without(shipped, path))
            for key in path:
                parsed = getattr(parsed, key)
            assert parsed == LATER_KEYS[tuple(path)]
            continue
        where = "data" + "".join(f".{k}" for k in path[:-1])
        with pytest.raises(DataConfigError, match=rf"{where}: missing key\(s\) \['{path[-1]}'\]"):
            parse_data_config(_without(shipped, path))


@pytest.mark.parametrize(
    "section, where",
    [((), "data"), (("held",), "data.held"), (("streams", "vision"), "data.streams.vision")],
)
def test_an_unknown_key_is_refused(shipped, section, where):
    cfg = copy.deepcopy(shipped)
    node = cfg
    for k in section:
        node = node[k]
    node["smoth_s"] = 0.1  # a typo of a real key
    with pytest.raises(DataConfigError, match=rf"{where}: unknown key\(s\) \['smoth_s'\]"):
        parse_data_config(cfg)


def test_bad_values_name_the_key(shipped):
    def bad(section: str, key: str, value):
        return shipped | {section: shipped[section] | {key: value}}

    vision = shipped["streams"]["vision"]
    cases = [
        (bad("held", "smooth_s", -1), r"data.held.smooth_s must be a number >= 0"),
        (bad("split", "val_fraction", 1.5), r"data.split.val_fraction must be in \(0, 1\)"),
        (bad("split", "method", 3), r"data.split.method must name a split method"),
        (bad("preprocess", "invert", "yes"), r"data.preprocess.invert must be true or false"),
        (
            shipped | {"preprocess": shipped["preprocess"] | {"fixed_box": [1, 2]}},  # old key
            r"data.streams.vision.box.fixed.box must be null or",
        ),
        (
            shipped
            | {"streams": shipped["streams"] | {"vision": {**vision, "box": {"source": "x"}}}},
            r"data.streams.vision.box.source must be one of \['annotations', 'tf', 'detecti",
        ),
        (
            shipped
            | {"streams": shipped["streams"] | {"vision": {**vision, "box": {"source": "tf"}}}},
            r"data.streams.vision.box.source=tf needs its settings in data.streams.vision.box.tf",
        ),
        (shipped | {"ingest_workers": 0}, r"data.ingest_workers must be an integer >= 1"),
        (
            shipped | {"streams": shipped["streams"] | {"smell": {}}},
            r"data.streams.smell: missing key 'type' \(image or vector\)",
        ),
        (
            shipped | {"streams": shipped["streams"] | {"smell": {"type": "odour"}}},
            r"data.streams.smell.type must be one of \['image', 'vector'\], got 'odour'",
        ),
        (
            shipped | {"streams": shipped["streams"] | {"Wrist-FT": {"type": "vector"}}},
            r"data.streams.Wrist-FT: a sense's name must be a lowercase identifier",
        ),
        (
            shipped | {"streams": shipped["streams"] | {"label": {"type": "vector"}}},
            r"data.streams.label: a sense's name must be .* other than",
        ),
        (shipped | {"modalities": ["vision", "smell"]}, r"data.streams.smell is not configured"),
    ]
    for cfg, message in cases:
        with pytest.raises(DataConfigError, match=message):
            parse_data_config(cfg)


def test_thresholds_that_do_not_apply_stay_out_of_the_cache_key(shipped):
    none = shipped | {"held": shipped["held"] | {"method": "none"}}
    other = none | {"held": none["held"] | {"on_threshold": 999.0}}
    a, b = (ingest_settings(parse_data_config(c)) for c in (none, other))
    assert a.fingerprint() == b.fingerprint() and a.held.on_threshold == 0.0
    forced = ingest_settings(parse_data_config(shipped))
    assert forced.held.on_threshold == shipped["held"]["on_threshold"]


def test_the_datamodule_is_built_from_the_parsed_config(tiny_cache_cfg):
    dm = build_datamodule(tiny_cache_cfg, load=["tactile"])
    assert dm.config == parse_data_config(tiny_cache_cfg) and dm.load == ["tactile"]
    with pytest.raises(DataConfigError, match=r"data.sync: missing key\(s\) \['window_ms'\]"):
        build_datamodule(_without(tiny_cache_cfg, ("sync", "window_ms")))


def test_inspect_and_export_frames_report_the_parsers_error(tmp_path: Path, capsys):
    from fillsense.apps.export_frames import main as export_main
    from fillsense.apps.inspect import main as inspect_main

    cfg = yaml.safe_load((Path(CONF_DIR) / "data" / "simulated.yaml").read_text())
    del cfg["streams"]["vision"]["every_nth"]
    robot = tmp_path / "arm.yaml"
    robot.write_text(yaml.safe_dump(cfg))
    assert load_data_config(str(robot))["streams"]["vision"] == {
        k: cfg["streams"]["vision"][k] for k in ("type", "topic", "box")
    }
    message = "data.streams.vision: missing key(s) ['every_nth']"
    assert inspect_main([str(tmp_path), "--data", str(robot)]) == 2
    assert message in capsys.readouterr().err
    assert export_main([str(tmp_path), "--out", str(tmp_path / "o"), "--data", str(robot)]) == 2
    assert message in capsys.readouterr().err
