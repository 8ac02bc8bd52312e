#!/usr/bin/env bash
# Bring up the SocketCAN virtual interface vcan0 (for the vcan tests and `-i socketcan -c vcan0`).
# Needs root and a kernel with CAN support (the vcan module); says clearly when it cannot.
set -euo pipefail
IFACE=${1:-vcan0}

if [ "$(id -u)" -ne 0 ]; then
  echo "vcan-up: needs root (try: sudo $0 $IFACE)" >&2
  exit 1
fi
if ip link show "$IFACE" >/dev/null 2>&1; then
  ip link set up "$IFACE"
  echo "vcan-up: $IFACE is up"
  exit 0
fi
if ! modprobe vcan 2>/dev/null; then
  echo "vcan-up: this kernel has no vcan module (no SocketCAN here); the vcan tests will skip" >&2
  exit 1
fi
if ! ip link add dev "$IFACE" type vcan 2>/dev/null; then
  echo "vcan-up: could not create $IFACE (the kernel refused: no CAN support?)" >&2
  exit 1
fi
ip link set up "$IFACE"
echo "vcan-up: $IFACE is up"
