#!/usr/bin/env bash
# Bring up a SocketCAN virtual interface. Idempotent.
#   bus/vcan-up.sh [CHANNEL] [--txqueuelen N] [--echo] [--fd]
# --echo loads vcan with echo=1, which netem needs to delay frames between local sockets.
# --fd sets mtu 72, so that the interface carries CAN FD frames (rhc-hil ... --fd).
set -euo pipefail
channel=vcan0; txqueuelen=1000; echo_opt=0; mtu=""
while [ $# -gt 0 ]; do
  case "$1" in
    --txqueuelen) txqueuelen="$2"; shift 2 ;;
    --echo) echo_opt=1; shift ;;
    --fd) mtu=72; shift ;;
    -h|--help) sed -n 2,4p "$0"; exit 0 ;;
    *) channel="$1"; shift ;;
  esac
done
if [ "$(id -u)" -ne 0 ]; then
  echo "vcan-up: must run as root (try: sudo $0 $channel)" >&2; exit 1
fi
if [ -e "/sys/class/net/$channel" ]; then
  if [ -n "$mtu" ] && [ "$(cat "/sys/class/net/$channel/mtu")" != "$mtu" ]; then
    ip link set "$channel" down  # the mtu changes only while the interface is down
    ip link set "$channel" mtu "$mtu"
  fi
  ip link set "$channel" txqueuelen "$txqueuelen" up
  echo "vcan-up: $channel already exists; set up (txqueuelen $txqueuelen, mtu $(cat "/sys/class/net/$channel/mtu"))"
  exit 0
fi
if [ ! -e /sys/module/vcan ]; then
  if ! modprobe vcan "echo=$echo_opt" 2>/dev/null; then
    echo "vcan-up: this kernel has no vcan module (modprobe vcan failed); use the loopback fallback bus (rhc-hil bus-server)" >&2; exit 2
  fi
elif [ "$echo_opt" = 1 ] && [ "$(cat /sys/module/vcan/parameters/echo 2>/dev/null || echo N)" != "Y" ]; then
  echo "vcan-up: vcan is loaded without echo=1; remove every vcan interface and rmmod vcan first" >&2; exit 3
fi
if ! ip link add dev "$channel" type vcan 2>/dev/null; then
  echo "vcan-up: cannot create $channel: the kernel has no vcan support" >&2; exit 2
fi
[ -z "$mtu" ] || ip link set "$channel" mtu "$mtu"
ip link set "$channel" txqueuelen "$txqueuelen" up
echo "vcan-up: $channel up (txqueuelen $txqueuelen, echo=$echo_opt, mtu $(cat "/sys/class/net/$channel/mtu"))"
