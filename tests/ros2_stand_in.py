"""A stand-in for rclpy and the ROS 2 message packages, as far as examples/ros2_node.py uses
them: ROS is not installable here. Its message classes are built from the vendored .msg text
(``fillsense.bags.msgdefs``), with rclpy's Python types (a numeric sequence an
``array.array``, a fixed-size numeric array a numpy array, a nested message an instance of
its class). ``rclpy.init(args)`` reads ``--ros-args`` as rcl does (``-p NAME:=VALUE`` as
YAML, ``-r FROM:=TO``), and a parameter's override must have its declared default's type
(rclpy refuses another, unless dynamically typed). ``spin`` delivers a bag's messages, in the
bag's order, to the node's subscriptions, each converted to its subscription's class, which
must be the bag's type of that topic; the node's clock reads each message's log time (the
/clock of ``ros2 bag play --clock`` under use_sim_time). ``round_trip`` encodes every
published message with the bags' own writer and decodes it with their reader."""

from __future__ import annotations

import array
import enum
import sys
import types
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from fillsense.bags.msgdefs import _PRIMITIVES, fields
from fillsense.bags.reader import Bag, LazyMessage
from fillsense.bags.writer import BagWriter

_CODES = {"bool": "b", "byte": "B", "char": "b", "uint8": "B", "int8": "b", "int16": "h",
          "uint16": "H", "int32": "i", "uint32": "I", "int64": "q", "uint64": "Q",
          "float32": "f", "float64": "d"}  # fmt: skip


def _split(ftype: str) -> tuple[str, bool, int | None]:
    """(base type, is an array, its fixed size or None)."""
    if "[" not in ftype:
        return ftype, False, None
    base, size = ftype[:-1].split("[")
    return base, True, int(size) if size else None


def _scalar(base: str, value: Any = None) -> Any:
    if base == "string":
        return "" if value is None else str(value)
    if base == "bool":
        return bool(value) if value is not None else False
    if base in ("float32", "float64"):
        return float(value or 0.0)
    return int(value or 0)


def _value(ftype: str, given: Any = None) -> Any:
    """A field's value in rclpy's type: the default where ``given`` is None."""
    base, is_array, size = _split(ftype)
    if base not in _PRIMITIVES:
        if not is_array:
            return message_class(base)() if given is None else from_decoded(given, base)
        return [from_decoded(g, base) for g in (given if given is not None else [])]
    if not is_array:
        return _scalar(base, given)
    if base in ("string", "wstring"):
        values = list(given) if given is not None else [""] * (size or 0)
        return [str(v) for v in values]
    if size is not None:  # a fixed-size numeric array: numpy, as rosidl_generator_py
        out = np.zeros(size, np.dtype(_CODES[base]))
        if given is not None:
            out[:] = np.asarray(given)
        return out
    if given is None:
        return array.array(_CODES[base])
    if isinstance(given, bytes | bytearray | memoryview):
        return array.array(_CODES[base], bytes(given))
    return array.array(_CODES[base], np.asarray(given).tolist())


@cache
def message_class(type_name: str) -> type:
    """The class of ``pkg/msg/Type`` (or ``pkg/Type``) from its vendored definition."""
    parts = type_name.split("/")
    full = f"{parts[0]}/msg/{parts[-1]}"
    spec = fields(full)  # raises KeyError for a type fillsense does not vendor

    def __init__(self, **given):
        if unknown := sorted(set(given) - {n for _, n in spec}):
            raise TypeError(f"{full} has no field {unknown}")  # rclpy asserts the same
        for ftype, name in spec:
            setattr(self, name, given[name] if name in given else _value(ftype))

    def __eq__(self, other):
        return type(other) is type(self) and to_plain(self) == to_plain(other)

    def __repr__(self):
        return f"{full}({to_plain(self)})"

    names = tuple(n for _, n in spec)
    body = {"__slots__": names, "__init__": __init__, "__eq__": __eq__, "__repr__": __repr__}
    cls = type(parts[-1], (), body)
    cls._type, cls._fields = full, spec
    return cls


def from_decoded(obj: Any, type_name: str) -> Any:
    """A message as rclpy delivers it, from what the bags' reader decoded."""
    if isinstance(obj, LazyMessage):
        obj = obj.decode()
    cls = message_class(type_name)
    return cls(**{name: _value(ftype, getattr(obj, name)) for ftype, name in cls._fields})


def to_plain(msg: Any) -> dict[str, Any]:
    """A message as nested dicts, lists, bytes and Python scalars: what the bags' writer
    takes, and a value to compare."""
    out = {}
    for ftype, name in type(msg)._fields:
        base, is_array, _ = _split(ftype)
        value = getattr(msg, name)
        if base not in _PRIMITIVES:
            out[name] = [to_plain(v) for v in value] if is_array else to_plain(value)
        elif is_array and base == "uint8":
            out[name] = bytes(np.asarray(value, np.uint8))
        elif is_array:
            out[name] = [_scalar(base, v) for v in np.asarray(value).tolist()]
        else:
            out[name] = _scalar(base, value)
    return out


def _plain_decoded(obj: Any, type_name: str) -> dict[str, Any]:
    return to_plain(from_decoded(obj, type_name))


def round_trip(published: list[tuple[str, Any]], folder: Path) -> list[dict]:
    """Each published message encoded with the bags' writer (CDR, its topic's type) and
    decoded with their reader: the decoded messages, as ``to_plain`` gives them."""
    with BagWriter(folder) as writer:
        for topic in dict.fromkeys(t for t, _ in published):
            writer.add_topic(topic, next(type(m)._type for t, m in published if t == topic))
        for i, (topic, msg) in enumerate(published):
            writer.write(topic, to_plain(msg), log_time_ns=i + 1)
    bag = Bag(folder)
    return [
        _plain_decoded(msg, bag.topics[topic].type)
        for topic, _, _, msg in bag.messages(list(bag.topics), time_base="log")
    ]


class HistoryPolicy(enum.Enum):
    KEEP_LAST = 1
    KEEP_ALL = 2


class ReliabilityPolicy(enum.Enum):
    RELIABLE = 1
    BEST_EFFORT = 2


class _Profile:
    def __init__(self, depth, history=None, reliability=None):
        self.depth, self.history, self.reliability = depth, history, reliability


def _param_type(value: Any) -> str:
    """rclpy's Parameter.Type of a value."""
    kinds = [(bool, "bool"), (int, "integer"), (float, "double"), (str, "string")]
    if isinstance(value, list):
        kind = {_param_type(v) for v in value}
        return f"{kind.pop()}_array" if len(kind) == 1 else "mixed array (refused)"
    return next(name for t, name in kinds if isinstance(value, t))


class StandIn:
    """The stand-in's state: what ``install`` puts in sys.modules, what the node did, and
    the bag that ``spin`` replays."""

    def __init__(self, bag: Path) -> None:
        self.bag = Bag(bag)
        self.overrides: dict[str, Any] = {}
        self.remaps: dict[str, str] = {}
        self.declared: dict[str, Any] = {}  # name -> the value the node got
        self.subscriptions: dict[str, tuple[type, Any, _Profile]] = {}
        self.publishers: dict[str, tuple[type, _Profile]] = {}
        self.published: list[tuple[str, Any]] = []
        self.logged: list[tuple[str, str]] = []
        self.now = 0

    def init(self, args=None) -> None:
        args = list(sys.argv if args is None else args)
        ros = args[args.index("--ros-args") + 1 :] if "--ros-args" in args else []
        for flag, rule in zip(ros[::2], ros[1::2], strict=True):
            name, _, value = rule.partition(":=")
            if flag == "-p":
                self.overrides[name] = yaml.safe_load(value)
            elif flag == "-r":
                self.remaps[name] = value
            else:
                raise ValueError(f"the stand-in reads -p and -r, not {flag}")

    def spin(self, node) -> None:
        wanted = {topic: topic for topic in self.subscriptions}
        for topic, _, log_time, msg in self.bag.messages(list(wanted), lazy=list(wanted)):
            kind, callback, _ = self.subscriptions[topic]
            recorded = self.bag.topics[topic].type
            assert kind._type == recorded, f"{topic}: subscribed as {kind._type}, is {recorded}"
            self.now = log_time
            callback(from_decoded(msg, recorded))

    def node_class(self) -> type:
        state = self

        class Node:
            def __init__(self, name):
                self.name = name
                self.use_sim_time = state.overrides.get("use_sim_time", False)

            def declare_parameter(self, name, default):
                value = state.overrides.get(name, default)
                if _param_type(value) != _param_type(default):
                    raise TypeError(  # rclpy's InvalidParameterTypeException
                        f"parameter {name}: declared {_param_type(default)}, "
                        f"given {_param_type(value)} ({value!r})"
                    )
                state.declared[name] = value
                return types.SimpleNamespace(name=name, value=value)

            def create_publisher(self, kind, topic, qos):
                topic = state.remaps.get(topic, topic)
                state.publishers[topic] = (kind, qos)
                publish = lambda msg: state.published.append((topic, msg))  # noqa: E731
                return types.SimpleNamespace(publish=publish)

            def create_subscription(self, kind, topic, callback, qos):
                state.subscriptions[state.remaps.get(topic, topic)] = (kind, callback, qos)

            def get_clock(self):
                now = types.SimpleNamespace(nanoseconds=state.now)
                return types.SimpleNamespace(now=lambda: now)

            def get_logger(self):
                return types.SimpleNamespace(
                    info=lambda m: state.logged.append(("info", m)),
                    warning=lambda m: state.logged.append(("warning", m)),
                )

            def destroy_node(self):
                pass

        return Node

    def install(self, monkeypatch) -> StandIn:
        """rclpy, rclpy.node, rclpy.qos, rosidl_runtime_py.utilities, std_msgs.msg and
        vision_msgs.msg, as modules."""
        modules = {
            "rclpy": {"init": self.init, "spin": self.spin, "shutdown": lambda: None},
            "rclpy.node": {"Node": self.node_class()},
            "rclpy.qos": {
                "QoSProfile": _Profile,
                "HistoryPolicy": HistoryPolicy,
                "ReliabilityPolicy": ReliabilityPolicy,
            },  # fmt: skip
            "rosidl_runtime_py": {},
            "rosidl_runtime_py.utilities": {"get_message": message_class},
            "std_msgs": {},
            "std_msgs.msg": {"String": message_class("std_msgs/msg/String")},
            "vision_msgs": {},
            "vision_msgs.msg": {
                "Classification": message_class("vision_msgs/msg/Classification"),
                "ObjectHypothesis": message_class("vision_msgs/msg/ObjectHypothesis"),
            },
        }
        for name, attrs in modules.items():
            module = types.ModuleType(name)
            for k, v in attrs.items():
                setattr(module, k, v)
            monkeypatch.setitem(sys.modules, name, module)
        return self
