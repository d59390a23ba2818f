"""The run, live in Foxglove: the same channels, schemas and rig-time stamps as its MCAP file,
served over the Foxglove WebSocket protocol by Foxglove's own SDK (`foxglove-sdk`).

It runs in the supervisor, far from the realtime loops, and never holds the run up: the SDK
queues each message for each client and drops what a slow client cannot take, so a slow or
absent viewer costs the file nothing.
"""

from __future__ import annotations

import contextlib
import logging

log = logging.getLogger("rig.live")
DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
BACKLOG = 1 << 15  # messages per client


class Live:
    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, name: str = "rig") -> None:
        import foxglove

        self._fg = foxglove
        # a lockstep run makes thousands of messages a second: room for a viewer that falls
        # behind for a few seconds (the SDK drops the oldest beyond it; the file keeps all)
        self.server = foxglove.start_server(name=name, host=host, port=port, message_backlog_size=BACKLOG)
        self.url = f"ws://{host}:{self.server.port}"
        self._channels: dict[str, object] = {}

    def advertise(self, topic: str, schema_name: str, schema: bytes) -> None:
        """Offer a topic before its first message (never raises: the file matters more)."""
        if topic in self._channels:
            return
        try:
            self._channels[topic] = self._fg.Channel(
                topic, schema=self._fg.Schema(name=schema_name, encoding="jsonschema", data=schema),
                message_encoding="json",
            )  # fmt: skip
        except Exception as exc:  # noqa: BLE001 - a live view must not end a run
            log.warning("live view: %s not offered: %s", topic, exc)

    def write(self, topic: str, schema_name: str, schema: bytes, log_time_ns: int, data: bytes) -> None:
        """One message, as the file has it (never raises: the file matters more)."""
        self.advertise(topic, schema_name, schema)
        try:
            self._channels[topic].log(data, log_time=log_time_ns)  # type: ignore[attr-defined]
        except Exception as exc:  # noqa: BLE001 - a live view must not end a run
            log.warning("live view: %s dropped: %s", topic, exc)

    def close(self) -> None:
        for ch in self._channels.values():
            with contextlib.suppress(Exception):  # closing
                ch.close()  # type: ignore[attr-defined]
        self.server.stop()
