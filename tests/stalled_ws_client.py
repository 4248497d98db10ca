"""A Foxglove WebSocket client that subscribes to every channel, then stops reading.

    python tests/stalled_ws_client.py PORT SECONDS

It connects to ws://127.0.0.1:PORT (retrying until the server listens) with a 4 KiB receive
buffer, subscribes to every channel the server has advertised, prints its own local port,
then reads nothing for SECONDS: the server's sends to it back up.
"""

import json
import socket
import sys
import time

from websockets.sync.client import connect


def main() -> None:
    port, seconds = int(sys.argv[1]), float(sys.argv[2])
    deadline = time.monotonic() + 30
    while True:
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        try:
            sock.connect(("127.0.0.1", port))
            break
        except OSError:
            sock.close()
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    ws = connect(f"ws://127.0.0.1:{port}", sock=sock, subprotocols=["foxglove.sdk.v1"], max_queue=1)
    channels = []
    while not channels:
        frame = ws.recv(timeout=30)
        if isinstance(frame, str) and json.loads(frame).get("op") == "advertise":
            channels = json.loads(frame)["channels"]
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]}
                                                              for c in channels]}))
    print(sock.getsockname()[1], flush=True)
    time.sleep(seconds)


if __name__ == "__main__":
    main()
