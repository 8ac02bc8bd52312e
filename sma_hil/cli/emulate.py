"""``sma-hil emulate``: the emulated rig on a bus, until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import sys

from .common import FAULTS_HELP, NewParser, add_bus_options, load_config, positive_float


def add(new: NewParser) -> None:
    from ..log.live import DEFAULT_ADDRESS

    p = new("emulate", help="the emulated rig on a bus, until stopped",
                       epilog=FAULTS_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_bus_options(p, "none: name one, or --slcan-pty")
    p.add_argument("--slcan-pty", action="store_true",
                   help="serve SLCAN on a new pseudo-terminal and print its path")
    p.add_argument("--config", metavar="F", help="TOML configuration file")
    p.add_argument("--lockstep", action="store_true", help="always run in lockstep")
    p.add_argument("--faults", metavar="SPEC", help="faults to inject (below)")
    p.add_argument("--rate", type=positive_float, metavar="HZ", help="sample rate, 100-2000 Hz")
    p.add_argument("--live", nargs="?", const=DEFAULT_ADDRESS, dest="live_view",
                   metavar="HOST:PORT",
                   help="serve the rig (its truth, samples, applied commands, frames, events) "
                        f"over the Foxglove WebSocket protocol (default {DEFAULT_ADDRESS}: this "
                        "machine only; another host only when named)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..rig import serve

    cfg = load_config(args)
    options = {"interface": args.interface, "channel": args.channel, "bitrate": args.bitrate,
               "slcan_pty": args.slcan_pty, "lockstep": args.lockstep,
               "faults_spec": args.faults, "rate_Hz": args.rate, "can_config": args.can_config}
    if args.live_view is None:
        return serve.serve_forever(cfg, **options)
    from ..log import live

    if args.rate is not None:       # the view's rig is the one serve_forever configures
        cfg = cfg.replace(loop={"rate_Hz": args.rate})
    view = live.start_rig(live.parse_address(args.live_view), cfg)
    try:
        host = f"[{view.host}]" if ":" in view.host else view.host
        print(f"sma-hil emulate: live view ws://{host}:{view.port}", file=sys.stderr,
              flush=True)
        return serve.serve_forever(cfg, **options, observer=view, events=view.event)
    finally:
        view.close()
