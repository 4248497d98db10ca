"""`rhc-hil foxglove`: the rig's telemetry served live to Foxglove over its WebSocket
protocol, in its well-known schemas (rhc_hil.telemetry.scene).

Its own process, fed only by Zenoh: it subscribes to rhc/** and never reaches a control loop.
The views are made on a thread of their own (rhc_hil.telemetry.views), so a slow Foxglove
client costs the subscriber nothing (the SDK gives each client its own queue).
"""

from __future__ import annotations

import time

SERVING = "rhc-hil foxglove: serving on ws://"  # the bridge's first line, once it listens


def exposure_warning(host: str) -> str | None:
    """The line to say when `host` is not a loopback address (None when it is)."""
    import ipaddress

    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    return None if loopback else (f"rhc-hil foxglove: listening on {host}, not loopback: anyone who can reach it "
                                  "can watch the robots")


class FoxgloveChannels:
    """A ViewFeed's sink: one Foxglove channel per view topic, made on first use (JSON with its
    schema for ours, the typed channel for a well-known type)."""

    def __init__(self, context=None) -> None:
        self.context = context
        self.channels: dict[str, object] = {}

    def __call__(self, name: str, message: object, log_time: int) -> None:
        """Log `message` on topic `name` at `log_time` (ns since the epoch)."""
        channel = self.channels.get(name)
        if channel is None:
            import foxglove
            import foxglove.channels as typed

            from .scene import schema_of

            if isinstance(message, dict):
                channel = foxglove.Channel(name, schema=schema_of(name) or {"type": "object"},
                                           message_encoding="json", context=self.context)
            else:
                kind = getattr(typed, f"{type(message).__name__}Channel")
                channel = kind(name, context=self.context)
            self.channels[name] = channel
        channel.log(message, log_time=log_time)


def serve(host: str, port: int, zenoh_config: str | None, duration: float, tag: str | None = None,
          say=print) -> int:
    """Serve the telemetry on ws://host:port until `duration` (0: on) or Ctrl-C; with `tag`,
    one run's robots only, by their short names (rhc_hil.telemetry.scene.SceneBook)."""
    import foxglove

    from .session import open_session
    from .views import ViewFeed

    server = foxglove.start_server(name="rhc-hil", host=host, port=port)
    session = open_session(zenoh_config)
    bridge = ViewFeed(FoxgloveChannels(), tag, session)
    bridge.start()
    subscriber = session.declare_subscriber("rhc/**", bridge.on_sample)
    tokens = session.liveliness().declare_subscriber("rhc/**", handler=bridge.on_liveliness, history=True)
    say(f"{SERVING}{host}:{server.port} (in Foxglove: Open connection, "
        f"Foxglove WebSocket, ws://{host}:{server.port})")
    warning = exposure_warning(host)
    if warning:
        say(warning)
    end = time.monotonic() + duration if duration else None
    try:
        while end is None or time.monotonic() < end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        bridge.wait_quiet()
    finally:
        subscriber.undeclare()
        tokens.undeclare()
        session.close()
        bridge.stop()
        server.stop()
    say(f"rhc-hil foxglove: {bridge.logged} messages served, {bridge.dropped} samples dropped")
    return 0
