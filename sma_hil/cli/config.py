"""``sma-hil config``: the configuration as TOML."""

from __future__ import annotations

import argparse
import sys

from .. import config
from ..errors import InputError
from .common import NewParser, load_config


def add(new: NewParser) -> None:
    p = new("config", help="print the configuration as TOML")
    p.add_argument("--config", metavar="F", help="TOML configuration file")
    p.add_argument("--defaults", action="store_true", help="print the complete defaults")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.defaults and args.config:
        raise InputError("config: --defaults prints the shipped defaults, --config a file over "
                         "them: give one of the two")
    cfg = config.Config() if args.defaults else load_config(args)
    sys.stdout.write(config.dumps(cfg))
    return 0
