"""A prediction run published live over the Foxglove WebSocket protocol (``pwm predict --live``).

The Foxglove SDK's server (``foxglove-sdk``) advertises every topic of the run when it starts, with the same
schemas and message bytes the MCAP file gets (``service.prediction_topics``), so a Foxglove app connected to
``ws://HOST:PORT`` shows what opening the file would. Each run has a ``foxglove.Context`` of its own: its channels
reach this server only, not the SDK's global sinks.

Messages are published as the run makes them, held back to the drive's own pace (``speed`` times real time, by log
time; 0: as fast as they come), since a viewer shows the newest message per topic and a faster-than-life replay
would flash past. A WebSocket viewer sees only what is published while it is subscribed, so by default the run
waits for the first subscription before it starts.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from service.errors import InvalidArgumentsError
from service.prediction_topics import EncodedMessage, TopicSpec

# A viewer subscribes topic by topic as its panels open; the run starts this long after the first subscription
# so the other panels' topics are subscribed before the first state goes out.
SUBSCRIBE_SETTLE_S = 1.0


class LiveViewError(InvalidArgumentsError):
    """The live view's server cannot start (the port is taken, the host is not local to this machine)."""


class LiveView:
    """A Foxglove WebSocket server with one channel per topic of a prediction run."""

    def __init__(self, specs: list[TopicSpec], host: str = "127.0.0.1", port: int = 8765, speed: float = 1.0) -> None:
        import foxglove

        if not speed >= 0 or speed == float("inf"):
            raise InvalidArgumentsError(f"--speed must be 0 (as fast as possible) or a positive factor, got {speed}")
        self.speed = float(speed)
        self._subscribed = threading.Event()
        self._context = foxglove.Context()
        self._channels: dict[str, Any] = {
            spec.topic: foxglove.Channel(
                spec.topic,
                message_encoding=spec.message_encoding,
                schema=foxglove.Schema(name=spec.schema_name, encoding=spec.schema_encoding, data=spec.schema_data),
                context=self._context,
            )
            for spec in specs
        }
        subscribed = self._subscribed

        class _Listener(foxglove.ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:
                subscribed.set()

        try:
            self._server = foxglove.start_server(
                name="pwm predict", host=host, port=port, context=self._context, server_listener=_Listener()
            )
        except Exception as exc:  # the SDK raises RuntimeError for a bind failure; anything else is as fatal here
            for channel in self._channels.values():
                channel.close()
            raise LiveViewError(f"cannot serve the live view on {host}:{port}: {exc}") from exc
        self.host = host
        self.port = int(self._server.port)
        self._clock: tuple[float, int] | None = None  # (wall time, log time) of the first message
        self._newest_ns = 0
        self.published = 0

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def wait_for_client(self, timeout_s: float | None = None, settle_s: float = SUBSCRIBE_SETTLE_S) -> bool:
        """Block until a client subscribes to any topic, then ``settle_s`` more (True), or ``timeout_s`` passes
        (False)."""
        if not self._subscribed.wait(timeout_s):
            return False
        time.sleep(settle_s)
        return True

    def write(self, message: EncodedMessage) -> None:
        """Publish one message, once the drive's clock has reached it."""
        self._pace(message.log_time_ns)
        self._channels[message.topic].log(message.data, log_time=message.log_time_ns)
        self.published += 1

    def _pace(self, log_time_ns: int) -> None:
        if self.speed == 0:
            return
        if self._clock is None:
            self._clock = (time.monotonic(), log_time_ns)
        # States trail the newest cloud by the future window, so the clock follows the newest log time seen.
        self._newest_ns = max(self._newest_ns, log_time_ns)
        wall0, log0 = self._clock
        due = wall0 + (self._newest_ns - log0) / 1e9 / self.speed
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)

    def close(self) -> None:
        for channel in self._channels.values():
            channel.close()
        self._server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
