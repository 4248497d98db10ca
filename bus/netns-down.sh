#!/usr/bin/env bash
# Remove the two namespaces of bus/netns-up.sh (and so their veth pair). Idempotent.
#   bus/netns-down.sh [CTL DRV]
set -euo pipefail
ctl=${1:-rhc-ctl}; drv=${2:-rhc-drv}
if [ "$(id -u)" -ne 0 ]; then echo "netns-down: must run as root" >&2; exit 1; fi
for ns in "$ctl" "$drv"; do
  if ip netns list | grep -qx "$ns\( .*\)\?"; then
    ip netns pids "$ns" | xargs -r kill 2>/dev/null || true
    ip netns del "$ns"
  fi
done
echo "netns-down: $ctl and $drv removed"
