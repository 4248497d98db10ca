#!/usr/bin/env bash
# Remove a SocketCAN virtual interface. Idempotent.   bus/vcan-down.sh [CHANNEL]
set -euo pipefail
channel="${1:-vcan0}"
if [ "$(id -u)" -ne 0 ]; then
  echo "vcan-down: must run as root (try: sudo $0 $channel)" >&2; exit 1
fi
if [ ! -e "/sys/class/net/$channel" ]; then
  echo "vcan-down: $channel does not exist; nothing to do"; exit 0
fi
ip link delete "$channel"
echo "vcan-down: $channel removed"
