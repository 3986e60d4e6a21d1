"""The watched replay live in Foxglove (``fillsense.stream RUN BAG --foxglove``): Foxglove's
WebSocket server, from the foxglove-sdk (the optional extra ``fillsense[foxglove]``), as a
writer of ``deploy.watch.Watch``. It serves the topics of ``--output-mcap``'s file with the
same ROS 2 CDR messages and ``ros2msg`` schemas (the bags' vendored definitions), so the
layout in examples/ shows either; Foxglove connects with Open connection, Foxglove WebSocket,
``ws://HOST:PORT``."""

from __future__ import annotations

import threading
import time
from typing import Any

from fillsense.bags.msgdefs import MSGDEFS
from fillsense.bags.writer import cdr_encoder, check_message


class LiveError(RuntimeError):
    """The live view cannot start; says what to install or change."""


class Live:
    """``add_topic`` and ``write`` as ``BagWriter``'s, each message logged to the server's
    clients at its log time. ``context``: the foxglove-sdk context to log in (a new one by
    default; a test adds its own sink to it). Use as a context manager: the server stops at
    the end."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, context: Any = None) -> None:
        try:
            import foxglove
        except ImportError:
            raise LiveError(
                "--foxglove needs the foxglove-sdk: pip install 'fillsense[foxglove]'"
            ) from None
        self._foxglove = foxglove
        self.context = context if context is not None else foxglove.Context()
        self._channels: dict[str, Any] = {}
        self._encoders: dict[str, Any] = {}
        self._types: dict[str, str] = {}
        self._subscribed: set[str] = set()
        self._first = threading.Event()
        live = self

        class _Listener(foxglove.ServerListener):
            def on_subscribe(self, client, channel) -> None:
                live._subscribed.add(channel.topic)
                live._first.set()

        try:
            self.server = foxglove.start_server(
                name="fillsense", host=host, port=port, context=self.context,
                server_listener=_Listener(),
            )  # fmt: skip
        except Exception as e:  # the SDK raises its own error on a port in use
            raise LiveError(f"--foxglove: cannot serve on {host}:{port} ({e})") from None
        self.url = f"ws://{host}:{self.server.port}"

    def add_topic(self, topic: str, msgtype: str, qos: str | None = None) -> None:
        schema = self._foxglove.Schema(
            name=msgtype, encoding="ros2msg", data=MSGDEFS[msgtype].encode()
        )
        self._channels[topic] = self._foxglove.Channel(
            topic, schema=schema, message_encoding="cdr", context=self.context
        )
        self._encoders[topic], self._types[topic] = cdr_encoder(msgtype), msgtype

    def write(self, topic: str, message: dict, log_time_ns: int, publish_time_ns=None) -> None:
        if topic in self._types:  # a topic's first message is checked, as the bag writer does
            check_message(message, self._types.pop(topic), topic)
        self._channels[topic].log(self._encoders[topic](message), log_time=int(log_time_ns))

    def wait_for_viewer(self, settle_s: float = 2.0) -> None:
        """Until a client subscribes, then until it has every topic or ``settle_s`` passed
        (Foxglove subscribes to its panels' topics one by one): what is logged before a
        client subscribes does not reach it."""
        self._first.wait()
        end = time.monotonic() + settle_s
        while time.monotonic() < end and not set(self._channels) <= self._subscribed:
            time.sleep(0.05)

    def close(self) -> None:
        self.server.stop()

    def __enter__(self) -> Live:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["Live", "LiveError"]
