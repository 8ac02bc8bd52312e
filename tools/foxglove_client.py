"""A Foxglove WebSocket client for the live-view benchmarks, run as its own process.

Connects to the server on 127.0.0.1:PORT (subprotocol ``foxglove.sdk.v1``), subscribes to every
channel it advertises and prints ``subscribed``; then takes the binary messages (waiting
``--delay-s`` after each: a slow client, its receive queue one message deep, so the server's
queue fills and drops) until the server closes, and prints how many it took.

    python tools/foxglove_client.py PORT [--delay-s S]
"""

from __future__ import annotations

import argparse
import asyncio
import json

import websockets


async def take(port: int, delay_s: float) -> int:
    """Subscribe to everything on ``port``; the number of messages taken until it closed."""
    n = 0
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                  max_size=None, max_queue=1 if delay_s > 0 else 16) as ws:
        try:
            async for frame in ws:
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "advertise":
                        subs = [{"id": c["id"], "channelId": c["id"]} for c in op["channels"]]
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        print("subscribed", flush=True)
                else:
                    n += 1
                    if delay_s > 0:
                        await asyncio.sleep(delay_s)
        except websockets.ConnectionClosed:
            pass
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("port", type=int)
    ap.add_argument("--delay-s", type=float, default=0.0,
                    help="wait after each message (a slow client)")
    args = ap.parse_args()
    print(asyncio.run(take(args.port, args.delay_s)), flush=True)


if __name__ == "__main__":
    main()
