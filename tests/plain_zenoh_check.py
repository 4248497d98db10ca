"""A telemetry consumer that uses only the plain zenoh API (no rhc-hil code).

    python tests/plain_zenoh_check.py SECONDS OUT.json

Joins the loopback mesh the documented way (peer, multicast scouting off, listen on
tcp/127.0.0.1:7447 if free, else connect to it), records every sample on rhc/** with its
encoding and payload, queries rhc/*/controller/config at the end, and writes a report.
"""

import json
import socket
import sys
import time

import zenoh


def config(listen: str, connect: list) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([listen]))
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    return cfg


def open_mesh() -> zenoh.Session:
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is not a listener
        try:
            probe.bind(("127.0.0.1", 7447))
            free = True
        except OSError:
            free = False
    if free:
        try:
            return zenoh.open(config("tcp/127.0.0.1:7447", []))
        except Exception:
            pass  # taken meanwhile: connect to whoever took it
    return zenoh.open(config("tcp/127.0.0.1:0", ["tcp/127.0.0.1:7447"]))


def main() -> None:
    seconds, out = float(sys.argv[1]), sys.argv[2]
    session = open_mesh()
    samples = []
    tokens = []
    sub = session.declare_subscriber("rhc/**", lambda s: samples.append(
        {"key": str(s.key_expr), "encoding": str(s.encoding), "received": time.time(),
         "payload": json.loads(s.payload.to_bytes())}))
    live = session.liveliness().declare_subscriber("rhc/**", history=True, handler=lambda s: tokens.append(
        {"key": str(s.key_expr), "kind": str(s.kind)}))
    time.sleep(seconds)
    config_replies = []
    for reply in session.get("rhc/*/controller/config"):
        if reply.ok is not None:
            config_replies.append(json.loads(reply.ok.payload.to_bytes()))
    sub.undeclare()
    live.undeclare()
    session.close()
    with open(out, "w") as handle:
        json.dump({"samples": samples, "tokens": tokens, "config": config_replies}, handle)


if __name__ == "__main__":
    main()
