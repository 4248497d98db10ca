"""Opening a Zenoh session that stays on loopback unless the user's own config says otherwise.

Default: peer mode, multicast scouting off, explicit tcp/127.0.0.1 endpoints. The first
session on the host listens on the well-known port; every later one listens on an
ephemeral loopback port and connects to it. Gossip (over those TCP links, not multicast)
then meshes the peers, so the mesh survives the first listener going away.
A `--zenoh-config FILE` (json5) replaces all of this.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

import zenoh

DEFAULT_PORT = 7447
HOST = "127.0.0.1"


class TelemetryConfigError(ValueError):
    """The Zenoh configuration is unusable; the message is one line."""


def _port_free(port: int) -> bool:
    with socket.socket() as sock:
        # SO_REUSEADDR: a just-closed listener's TIME_WAIT sockets must not look like a live one
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((HOST, port))
            return True
        except OSError:
            return False


def loopback_config(listen_port: int | None, connect_port: int | None) -> zenoh.Config:
    """Peer mode on 127.0.0.1 only, no multicast scouting."""
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    listen = [f"tcp/{HOST}:{listen_port if listen_port is not None else 0}"]
    connect = [f"tcp/{HOST}:{connect_port}"] if connect_port is not None else []
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    return config


def load_user_config(path: str | Path) -> zenoh.Config:
    """The user's json5 config, as it is (router, TLS, access control...)."""
    path = Path(path)
    if not path.exists():
        raise TelemetryConfigError(f"zenoh config {path} does not exist")
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises ZError with a multi-line message
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise TelemetryConfigError(f"zenoh config {path}: {first}") from None


def open_session(config_path: str | Path | None = None, port: int = DEFAULT_PORT) -> zenoh.Session:
    """A Zenoh session: the user's config, or the loopback default described above."""
    if config_path:
        return zenoh.open(load_user_config(config_path))
    if _port_free(port):
        try:
            return zenoh.open(loopback_config(port, None))
        except Exception:
            pass  # another process took the port meanwhile: join it instead
    return zenoh.open(loopback_config(None, port))
