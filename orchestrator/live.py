"""`cosim run --live [PORT]`: the run's channels served over the Foxglove WebSocket protocol
while it happens (foxglove-sdk's server), loopback only.

Every channel the trace records is served under the same topic, schema and encoding, and
every message with the same bytes and log time, as the recorder writes it: Foxglove's
"Open connection" to ws://127.0.0.1:PORT shows what opening the trace afterwards shows, and
the shipped layout works on both. The recorder hands each message to ``LiveView.log`` on
its writer thread, after writing it, so the lockstep loop does not wait for a viewer
(measured: benchmarks/live_cost.py).

The server has its own foxglove.Context, so nothing else in the process logs to it.
"""

from __future__ import annotations

import foxglove

DEFAULT_PORT = 8765


class LiveView:
    def __init__(self, port: int = DEFAULT_PORT, host: str = "127.0.0.1", name: str = "mmwave-cosim"):
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        self.port = self.server.port
        self._channels: dict[str, foxglove.Channel] = {}

    def advertise(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                  message_encoding: str) -> None:
        if topic not in self._channels:
            self._channels[topic] = foxglove.Channel(
                topic, message_encoding=message_encoding, context=self.context,
                schema=foxglove.Schema(name=schema_name, encoding=schema_encoding, data=schema_data))

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        self._channels[topic].log(data, log_time=log_time_ns)

    def close(self) -> None:
        for channel in self._channels.values():
            channel.close()
        self.server.stop()
