"""Turn decoded ROS messages into modality vectors, as the data config says.

A source is one topic and a selector:
- ``names`` (``sensor_msgs/msg/JointState`` style): entries picked and ordered by the
  ``name_field`` array, each of ``fields`` a parallel array; vector = fields x names.
- ``array`` + ``key`` + ``keys`` (``sensor_pkg/msg/AllSensors`` style): entries of an array
  of structs matched by a key field (never by position); vector = keys x fields.
- neither: ``fields`` are dotted paths to numbers or numeric arrays (``wrench.force.x``,
  ``data``), concatenated.
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from operator import attrgetter
from typing import Any

import numpy as np


class FieldError(ValueError):
    """A field path or selector that does not fit the message; names topic and field."""


class MissingEntries(Exception):  # noqa: N818 - an expected, counted event, not a failure
    """The message lacks a selected joint name or sensor id: drop it and count it."""


def get_path(msg: Any, path: str) -> Any:
    value = msg
    for part in path.split("."):
        try:
            value = getattr(value, part)
        except AttributeError:
            inside = f" in {path!r}" if part != path else ""
            raise FieldError(f"no field {part!r}{inside}{_fields_hint(value, part)}") from None
    return value


def _fields_hint(value: Any, wanted: str) -> str:
    """The fields ``value`` has, nearest to ``wanted`` first, for an error that names a
    field it lacks."""
    try:
        names = [k for k in vars(value) if not k.startswith("_")]
    except TypeError:  # no __dict__: a dataclass with slots (rosbags' messages)
        names = list(getattr(value, "__dataclass_fields__", None) or ())
    if not names:
        return ""
    names.sort(key=lambda n: -difflib.SequenceMatcher(None, wanted, n).ratio())
    return f" (it has, nearest first: {', '.join(names)})"


@dataclass(frozen=True)
class Source:
    topic: str
    fields: tuple[str, ...]
    names: tuple[str, ...] | None = None
    name_field: str = "name"
    array: str | None = None
    key: str | None = None
    keys: tuple | None = None

    @classmethod
    def from_config(cls, cfg: dict, where: str) -> Source:
        known = {"topic", "fields", "names", "name_field", "array", "key", "keys"}
        if unknown := set(cfg) - known:
            raise FieldError(f"{where}: unknown key(s) {sorted(unknown)}; known: {sorted(known)}")
        if "topic" not in cfg or not cfg.get("fields"):
            raise FieldError(f"{where}: needs a topic and a non-empty list of fields")
        if (cfg.get("array") is None) != (cfg.get("key") is None) or (
            cfg.get("array") is not None and not cfg.get("keys")
        ):
            raise FieldError(f"{where}: array, key and keys go together")
        if cfg.get("names") is not None and cfg.get("array") is not None:
            raise FieldError(f"{where}: use either names or array/key/keys, not both")

        def tup(v):
            return None if v is None else tuple(v)

        return cls(
            topic=cfg["topic"],
            fields=tuple(cfg["fields"]),
            names=tup(cfg.get("names")),
            name_field=cfg.get("name_field", "name"),
            array=cfg.get("array"),
            key=cfg.get("key"),
            keys=tup(cfg.get("keys")),
        )

    @property
    def size(self) -> int | None:
        """Vector length when the config fixes it (names/keys); None for plain paths."""
        if self.names is not None:
            return len(self.names) * len(self.fields)
        if self.keys is not None:
            return len(self.keys) * len(self.fields)
        return None

    def labels(self, width: int | None = None) -> list[str]:
        """A name per vector element, for logs and inspection."""
        if self.names is not None:
            return [f"{f}[{n}]" for f in self.fields for n in self.names]
        if self.keys is not None:
            return [f"{self.array}[{self.key}={k}].{f}" for k in self.keys for f in self.fields]
        return (
            list(self.fields)
            if width in (None, len(self.fields))
            else [f"{self.topic}[{i}]" for i in range(width)]
        )

    def extract(self, msg: Any, rows: int | None = None) -> np.ndarray:
        """float64 vector; raises MissingEntries or FieldError. With ``rows``, the (rows, d)
        vectors of that many messages read at once: ``msg`` is then a message whose values
        have a leading axis of ``rows`` and whose names, keys and counts they share
        (``fastcdr.columns_decoder``), row for row what each gives alone, and MissingEntries
        is for all of them."""
        try:
            if self.names is not None:
                return self._by_name(msg, rows)
            if self.array is not None:
                return self._by_key(msg, rows)
            if rows is not None:
                return np.concatenate([_rows(get_path(msg, f), rows) for f in self.fields], 1)
            parts = [np.asarray(get_path(msg, f), dtype=np.float64).ravel() for f in self.fields]
            return np.concatenate(parts)
        except FieldError as e:
            raise FieldError(f"topic {self.topic}: {e}") from None
        except (TypeError, ValueError) as e:
            raise FieldError(f"topic {self.topic}: field values are not numeric ({e})") from None

    # A message's fields are read tens of thousands of times per dataset: each path is
    # compiled once (attrgetter reads a dotted path in C); a path that does not fit is read
    # again by get_path, for its error.
    @cached_property
    def _getters(self) -> dict[str, Any]:
        paths = [self.name_field, *self.fields, *([self.array, self.key] if self.array else [])]
        return {path: attrgetter(path) for path in paths}

    @cached_property
    def _name_indices(self) -> dict[tuple[str, ...], np.ndarray | None]:
        return {}  # the message's names -> the positions of self.names (None: one is absent)

    def _get(self, obj: Any, path: str) -> Any:
        try:
            return self._getters[path](obj)
        except AttributeError:
            return get_path(obj, path)  # raises the FieldError that names the field

    def _by_name(self, msg: Any, rows: int | None = None) -> np.ndarray:
        names = tuple(self._get(msg, self.name_field))
        idx = self._name_indices.get(names, False)
        if idx is False:
            index = {n: i for i, n in enumerate(names)}
            idx = (
                np.array([index[n] for n in self.names], np.intp)
                if all(n in index for n in self.names)
                else None
            )
            if len(self._name_indices) > 64:  # drivers publish the same names every time
                self._name_indices.clear()
            self._name_indices[names] = idx
        if idx is None:
            raise MissingEntries()
        out = []
        for f in self.fields:
            values = self._get(msg, f)
            if rows is not None:  # (rows, entries) arrays, else a field they share
                values = np.asarray(values, dtype=np.float64)
                if values.ndim != 2:
                    raise TypeError(f"{f} is not an array")
                if values.shape[1] != len(names):
                    raise MissingEntries()
                out.append(values[:, idx])
                continue
            if len(values) != len(names):
                raise MissingEntries()  # JointState may leave velocity/effort empty
            out.append(np.asarray(values, dtype=np.float64)[idx])
        return np.concatenate(out, axis=-1)

    def _by_key(self, msg: Any, rows: int | None = None) -> np.ndarray:
        key, getters = self._getters[self.key], [self._getters[f] for f in self.fields]
        try:
            entries = {key(e): e for e in self._get(msg, self.array)}
            try:
                chosen = [entries[k] for k in self.keys]
            except KeyError:
                raise MissingEntries() from None
            if rows is not None:  # one number per entry and field, as float() takes alone
                values = [_rows(g(e), rows) for e in chosen for g in getters]
                if any(v.shape[1] != 1 for v in values):
                    raise TypeError("an entry's field holds more than one number")
                return np.concatenate(values, axis=1)
            return np.array([float(g(e)) for e in chosen for g in getters])
        except AttributeError:  # an entry lacks the key or a field: get_path names it
            for e in self._get(msg, self.array):
                for path in (self.key, *self.fields):
                    get_path(e, path)
            raise

    def entries_in(self, msg: Any) -> list:
        """The joint names (``names``) or keys (``array``/``key``) that ``msg`` holds, in its
        order; [] for plain field paths."""
        if self.names is not None:
            return list(get_path(msg, self.name_field))
        if self.array is not None:
            return [get_path(e, self.key) for e in get_path(msg, self.array)]
        return []

    def missing_in(self, msg: Any) -> list[str]:
        """Which selected names/keys/fields a sample message lacks (for inspection)."""
        try:
            if self.names is not None:
                present = set(get_path(msg, self.name_field))
                missing = [f"name {n!r}" for n in self.names if n not in present]
                return missing + [f"field {f!r}" for f in self.fields if not _has(msg, f)]
            if self.array is not None:
                entries = list(get_path(msg, self.array))
                present = {get_path(e, self.key) for e in entries}
                missing = [f"{self.key} {k!r}" for k in self.keys if k not in present]
                if entries:
                    missing += [f"field {f!r}" for f in self.fields if not _has(entries[0], f)]
                return missing
            return [f"field {f!r}" for f in self.fields if not _has(msg, f)]
        except FieldError as e:
            return [str(e)]


def _rows(value: Any, n: int) -> np.ndarray:
    """A field of n messages read at once as (n, k) float64: a value they share (a sensor's
    id) repeated for each."""
    a = np.asarray(value, dtype=np.float64)
    return np.broadcast_to(a, (n, 1)) if a.ndim == 0 else a.reshape(n, -1)


def _has(msg: Any, path: str) -> bool:
    try:
        get_path(msg, path)
        return True
    except FieldError:
        return False


def sources_from_config(modality: str, cfg: dict) -> list[Source]:
    srcs: Sequence[dict] = cfg.get("sources") or []
    if not srcs:
        raise FieldError(f"data.streams.{modality}: needs a list of sources")
    return [
        Source.from_config(dict(s), f"data.streams.{modality}.sources[{i}]")
        for i, s in enumerate(srcs)
    ]
