#!/usr/bin/env bash
# Bring up SocketCAN virtual interfaces (default vcan0 and vcan1: the vcan tests use both; a run
# uses `-i socketcan -c vcan0`). Needs root and a kernel with CAN support (the vcan module);
# says clearly when it cannot. Where the kernel has no CAN: tools/vcan/vcan-vm.
set -euo pipefail
if [ "$#" -eq 0 ]; then set -- vcan0 vcan1; fi

if [ "$(id -u)" -ne 0 ]; then
  echo "vcan-up: needs root (try: sudo $0 $*)" >&2
  exit 1
fi
for iface in "$@"; do
  if ! ip link show "$iface" >/dev/null 2>&1; then
    if ! modprobe vcan 2>/dev/null && ! grep -qsw vcan /proc/modules; then
      echo "vcan-up: this kernel has no vcan module (no SocketCAN here): use tools/vcan/vcan-vm" >&2
      exit 1
    fi
    if ! ip link add dev "$iface" type vcan 2>/dev/null; then
      echo "vcan-up: could not create $iface (the kernel refused: no CAN support?)" >&2
      exit 1
    fi
  fi
  ip link set up "$iface"
  echo "vcan-up: $iface is up"
done
