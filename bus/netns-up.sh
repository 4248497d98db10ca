#!/usr/bin/env bash
# Two "hosts" on this one: network namespaces joined by a veth pair, nothing else in them.
#   bus/netns-up.sh [CTL DRV] [--delay MS]
# CTL (default rhc-ctl) gets 10.77.0.1/24 on CTL0, DRV (default rhc-drv) 10.77.0.2/24 on
# DRV0; each has its loopback up and no other link, so no traffic leaves them. --delay adds
# MS of netem delay each way on the veth. Idempotent. `rhc-hil run --netns CTL:DRV` runs the
# controller in CTL and the drive, the bus server and a Zenoh router in DRV.
set -euo pipefail
ctl=rhc-ctl; drv=rhc-drv; delay=""; names=()
while [ $# -gt 0 ]; do
  case "$1" in
    --delay) delay="$2"; shift 2 ;;
    -h|--help) sed -n 2,7p "$0"; exit 0 ;;
    *) names+=("$1"); shift ;;
  esac
done
[ ${#names[@]} -eq 0 ] || { ctl=${names[0]}; drv=${names[1]:?netns-up: give both names, CTL and DRV}; }
if [ "$(id -u)" -ne 0 ]; then echo "netns-up: must run as root" >&2; exit 1; fi
command -v ip >/dev/null || { echo "netns-up: needs ip (Debian package iproute2)" >&2; exit 2; }
for ns in "$ctl" "$drv"; do
  ip netns list | grep -qx "$ns\( .*\)\?" || ip netns add "$ns"
  ip -n "$ns" link set lo up
done
if ! ip -n "$ctl" link show "${ctl}0" >/dev/null 2>&1; then
  ip link add "${ctl}0" netns "$ctl" type veth peer name "${drv}0" netns "$drv"
  ip -n "$ctl" addr add 10.77.0.1/24 dev "${ctl}0"
  ip -n "$drv" addr add 10.77.0.2/24 dev "${drv}0"
fi
ip -n "$ctl" link set "${ctl}0" up
ip -n "$drv" link set "${drv}0" up
if [ -n "$delay" ]; then
  for pair in "$ctl:${ctl}0" "$drv:${drv}0"; do
    ip -n "${pair%%:*}" link set dev "${pair#*:}" up
    tc -n "${pair%%:*}" qdisc replace dev "${pair#*:}" root netem delay "${delay}ms"
  done
fi
echo "netns-up: $ctl (10.77.0.1) <-> $drv (10.77.0.2)${delay:+, netem ${delay} ms each way}"
