"""The config keys of older runs: the one table of keys renamed since, and of keys added
since with the value older runs ran under. A command line of an old name is read as the new
key (``strategies.config.with_aliases``); an old run's metrics.json is read under the new
names and pools with new runs of the same setting (``rundir.scan.setting``). The standard
library only.

A ``*`` stands for any one key (a sense's name under ``data.streams``): an old key with it
moves under the same name; an old key without it moves to each sense whose node holds the
key after the ``*`` (``box``: the cameras), as does an added key."""

from __future__ import annotations

from typing import Any

# Old dotted key -> its new one. The experiment-wide stacking of mid fusion moved from the
# strategy's config (conf/strategy/mid_fusion.yaml, which keeps the old keys as null aliases
# so that ``strategy.stacking=in_sample`` still works) to a config group of its own
# (conf/stacking/).
RENAMED_KEYS: dict[str, str] = {
    "strategy.stacking": "stacking.method",
    "strategy.folds": "stacking.folds",
    "strategy.evaluate_with": "stacking.evaluate_with",
    # A camera's boxes became one of several box sources (issue 47): the COCO file, the
    # interpolation tolerance (once for every camera) and the fixed box (once for every
    # camera, what predict fell back on without annotations) moved under streams.<cam>.box
    "data.streams.*.annotations": "data.streams.*.box.annotations.file",
    "data.preprocess.box_tolerance_ms": "data.streams.*.box.annotations.tolerance_ms",
    "data.preprocess.fixed_box": "data.streams.*.box.fixed.box",
}

# Key added since older runs wrote their metrics.json -> the value they ran under (what their
# config would have said).
ADDED_KEYS: dict[str, Any] = {
    "strategy.sense_dropout": 0.0,
    "strategy.sense_dropout_mode": "replace",
    # a holdout ignores it; a k-fold run written before it dealt its folds by its run seed,
    # so such a run pooled with newer ones holds out other groups under the same fold: rerun it
    "data.split.fold_seed": 0,
    # every camera's boxes were the annotations before the box sources, interpolated within
    # the shipped tolerance where a config gave none (a camera's old key beside new ones)
    "data.streams.*.box.source": "annotations",
    "data.streams.*.box.annotations.tolerance_ms": 400.0,
}


def _matched(pattern: str, key: str) -> str | None:
    """What ``*`` stands for where ``key`` fits ``pattern`` ("" without a ``*``), else None."""
    p, k = pattern.split("."), key.split(".")
    if len(p) != len(k) or any(a not in ("*", b) for a, b in zip(p, k, strict=True)):
        return None
    return next((b for a, b in zip(p, k, strict=True) if a == "*"), "")


def old_names(key: str) -> tuple[str, ...]:
    """The names ``key`` had in older runs' configs (none where it was never renamed)."""
    return tuple(
        old.replace("*", star)
        for old, new in RENAMED_KEYS.items()
        if (star := _matched(new, key)) is not None
    )


def added_value(key: str, default: Any = None) -> Any:
    """The value runs older than ``key`` ran under (``ADDED_KEYS``), else ``default``."""
    for added, value in ADDED_KEYS.items():
        if _matched(added, key) is not None:
            return value
    return default


def _get(tree: Any, parts: list[str]) -> Any:
    for part in parts:
        if not isinstance(tree, dict) or part not in tree:
            return None
        tree = tree[part]
    return tree


def _expand(tree: dict, parts: list[str], star: str | None) -> list[tuple[list[str], str]]:
    """The concrete paths of ``parts`` in ``tree`` with what ``*`` stood for: ``star`` where
    given, else each key at the ``*`` whose node holds the key after it (the cameras, for
    ``streams.*.box``)."""
    if "*" not in parts:
        return [(parts, "")]
    at = parts.index("*")
    names = [star] if star is not None else list(_get(tree, parts[:at]) or {})
    out = []
    for name in names:
        node = _get(tree, parts[:at] + [name])
        if star is not None or (isinstance(node, dict) and parts[at + 1] in node):
            out.append((parts[:at] + [name] + parts[at + 1 :], name))
    return out


def renamed_in(tree: dict[str, Any], root: str) -> tuple[dict[str, Any], list[str]]:
    """``tree`` (the config node at ``root``, e.g. ``data``) with its old keys moved to
    their new names (a new key already set, not null, wins) and the keys with a ``*`` added
    since set to the value older configs ran under; and one line per old key moved. A copy:
    ``tree`` is not changed."""
    import copy

    tree, moved = copy.deepcopy(tree), []
    prefix = root + "."
    for old, new in RENAMED_KEYS.items():
        if not (old.startswith(prefix) and new.startswith(prefix)):
            continue
        o, n = old[len(prefix) :].split("."), new[len(prefix) :].split(".")
        for path, star in _expand(tree, o, None) if "*" in o else [(o, None)]:
            node = _get(tree, path[:-1])
            if not isinstance(node, dict) or path[-1] not in node:
                continue
            value = node.pop(path[-1])
            for target, _ in _expand(tree, n, star):
                parent = tree
                for part in target[:-1]:
                    parent = parent.setdefault(part, {})
                if parent.get(target[-1]) is None:  # a new key's own value wins
                    parent[target[-1]] = value
                moved.append(f"{prefix}{'.'.join(path)} is now {prefix}{'.'.join(target)}")
    for added, value in ADDED_KEYS.items():
        if added.startswith(prefix) and "*" in added:  # a plain one: its default where parsed
            for target, _ in _expand(tree, added[len(prefix) :].split("."), None):
                node = _get(tree, target[:-1])
                if isinstance(node, dict):
                    node.setdefault(target[-1], value)
    return tree, moved
