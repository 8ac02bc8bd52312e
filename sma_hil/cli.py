"""The ``sma-hil`` command line: thin wrappers over library functions.

Bad input (an unknown option, a malformed or out-of-range configuration, a bad profile, a
missing file) prints one line to stderr and exits with code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from . import __version__, config, outputs
from .errors import InputError


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0: {text!r}")
    return value


def _load_config(args: argparse.Namespace) -> config.Config:
    return config.load(args.config)


def _cmd_config(args: argparse.Namespace) -> int:
    cfg = config.Config() if args.defaults else _load_config(args)
    sys.stdout.write(config.dumps(cfg))
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    from . import api

    cfg = _load_config(args)
    spec = args.profile or cfg.loop.profile
    duration = args.duration if args.duration is not None else cfg.loop.duration_s
    dt = args.dt if args.dt is not None else 1.0 / cfg.loop.rate_Hz
    out = args.out
    if out == "-":
        _write_csv(sys.stdout, api.simulate(cfg, profile=spec, duration_s=duration, dt_s=dt))
        return 0
    path = outputs.check(out, "--out", force=args.force)
    if path.suffix.lower() not in (".csv", ".mcap"):
        raise InputError(f"simulate: --out must end in .csv or .mcap (got {out})")
    rows = api.simulate(cfg, profile=spec, duration_s=duration, dt_s=dt)
    with outputs.atomic(path) as tmp:
        if path.suffix.lower() == ".mcap":
            _write_mcap(tmp, cfg, rows, spec)
        else:
            _write_csv_file(tmp, rows)
    print(f"wrote {len(rows)} samples ({duration:g} s at dt {dt:g} s, {spec}) to {out}",
          file=sys.stderr)
    return 0


def _write_csv_file(path: Path, rows) -> None:
    try:
        with path.open("w", newline="", encoding="utf-8") as fh:
            _write_csv(fh, rows)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror}") from None


def _write_mcap(path: Path, cfg: config.Config, rows, spec: str) -> None:
    """The simulation as an sma-hil log: /plant/truth and /rig/command per sample, log time
    t_s on a synthetic clock, seq the sample index."""
    from .log.recorder import Recorder
    from .plant import model

    p = model.Params.from_config(cfg)
    t_ns = round(rows[0, 0] * 1e9)
    with Recorder(path, config_toml=config.dumps(cfg), bus="none (offline simulation)",
                  can_frames=False, blocking=True) as rec:
        rec.event(t_ns, "info", "start", f"simulate {spec}")
        for k, (t, v, th, om, sig, temp, xi, eps) in enumerate(rows.tolist()):
            t_ns = round(t * 1e9)
            rec.command(t_ns, k, model.volts_to_duty(p, v), v)
            rec.truth(t_ns, k, th, om, sig, temp, xi, eps)
        rec.event(t_ns, "info", "stop", f"simulate: {len(rows)} samples")
    if rec.stats.error is not None:
        raise InputError(f"cannot write {path}: {rec.stats.error}")


def _cmd_replay(args: argparse.Namespace) -> int:
    from .log import replay

    return replay.main(args.file, args.estimator, args.out, force=args.force)


def _cmd_review(args: argparse.Namespace) -> int:
    import json

    from .log import reader, review

    if args.plot:
        outputs.check(args.plot, "--plot", force=args.force, inputs=(args.file,))
    log = reader.read_log(args.file, progress=sys.stderr.isatty())
    if log.recovery is not None:
        print(f"sma-hil review: warning: {args.file}: {log.recovery.describe()}",
              file=sys.stderr)
    figures = review.summarize(log)
    if args.plot:
        from .log.plot import plot

        plot(log, figures, args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        outputs.console().print(review.table(figures, Path(args.file).name))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from .log import export

    return export.main(args.file, args.to, force=args.force)


def _cmd_study(args: argparse.Namespace) -> int:
    from . import study

    return study.main(args.file, scheduler=args.scheduler, workers=args.workers,
                      out_dir=args.out)


def _cmd_identify(args: argparse.Namespace) -> int:
    from . import identify

    return identify.main(args.logs, args.params, args.out, args.plot, args.json, args.force,
                         starts=args.starts, jobs=args.jobs, scheduler=args.scheduler)


def _add_bus_options(p: argparse.ArgumentParser, default: str) -> None:
    g = p.add_argument_group(f"bus (python-can conventions; default: {default})")
    g.add_argument("-i", "--interface", help="python-can interface (socketcan, slcan, ...)")
    g.add_argument("-c", "--channel", help="channel (can0, vcan0, /dev/ttyACM0, /dev/pts/N, ...)")
    g.add_argument("-b", "--bitrate", type=int, help="bitrate in bit/s")
    g.add_argument("--can-config", action="store_true",
                   help="take the bus from python-can's own configuration (CAN_INTERFACE, "
                        "CAN_CHANNEL, ~/.canrc), which is otherwise never used")


def _cmd_run(args: argparse.Namespace) -> int:
    from . import api
    from .runtime import session

    outcome = api.run(
        _load_config(args), controller=args.controller, log=args.log, live=not args.quiet,
        interface=args.interface, channel=args.channel, bitrate=args.bitrate,
        profile=args.profile, reference=args.reference, duration_s=args.duration,
        rate_Hz=args.rate, estimator=args.estimator, lockstep=args.lockstep,
        faults=args.faults, force=args.force, can_config=args.can_config,
        live_view=args.live_view)
    try:
        session.print_summary(outcome, sys.stdout)
        sys.stdout.flush()
    except BrokenPipeError:          # `| head`: the run's outcome stands
        _stdout_gone()
    return outcome.exit_code


def _cmd_emulate(args: argparse.Namespace) -> int:
    from .rig import serve

    cfg = _load_config(args)
    options = {"interface": args.interface, "channel": args.channel, "bitrate": args.bitrate,
               "slcan_pty": args.slcan_pty, "lockstep": args.lockstep,
               "faults_spec": args.faults, "rate_Hz": args.rate, "can_config": args.can_config}
    if args.live_view is None:
        return serve.serve_forever(cfg, **options)
    from .log import live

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


def _write_csv(fh, rows) -> None:
    from .plant import model

    writer = csv.writer(fh, lineterminator="\n")
    writer.writerow(model.SIM_COLUMNS)
    writer.writerows([f"{v:.10g}" for v in row] for row in rows.tolist())


PROFILES_HELP = """\
voltage profiles (--profile), effective volts:
  constant:volts=V
  switching-step[:high=9,low=6,t_high=10,t_low=20]   high V until t_high s, low until t_low, 0 V
  sinusoid[:amplitude=10,omega=0.5,offset=0]         |offset + amplitude sin(omega t)|
  csv:path=FILE                                      columns t_s, voltage_V
  ident[:high=8.2,low=7.2,seed=0]                    the identification input (60 s)
"""
REFERENCES_HELP = """\
angle references (--reference, with --controller pid), rad:
  step:theta=R[,t=S]   constant:theta=R   sinusoid:amplitude=R,omega=W[,offset=R]
  csv:path=FILE        columns t_s, theta_rad
"""
FAULTS_HELP = """\
faults (--faults key=value,...; rates per sample, seeded):
  drop=R delay=R[,delay_periods=N] duplicate=R reorder=R corrupt=R replay=R[,replay_age=N]
  spike=R[,spike_counts=N] stuck_at_s=T[,stuck_for_s=D] slip_at_s=T[,slip_counts=N]
  sag_at_s=T[,sag_for_s=D,sag_V=V] cmd_drop=R stop_after=N seed=S
"""


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (also used by tests and the README's usage)."""
    from .log.live import DEFAULT_ADDRESS

    parser = _Parser(prog="sma-hil", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"sma-hil {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("config", help="print the configuration as TOML")
    p.add_argument("--config", metavar="F", help="TOML configuration file")
    p.add_argument("--defaults", action="store_true", help="print the complete defaults")
    p.set_defaults(func=_cmd_config)

    p = sub.add_parser("simulate", help="the plant model alone, offline, no bus",
                       epilog=PROFILES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="F", help="TOML configuration file")
    p.add_argument("--profile", metavar="P", help="voltage profile (default: loop.profile)")
    p.add_argument("--duration", type=_positive_float, metavar="S", help="seconds")
    p.add_argument("--dt", type=_positive_float, metavar="S", help="sample time in seconds")
    p.add_argument("--out", default="-", metavar="FILE",
                   help="FILE.csv or FILE.mcap (default: CSV on stdout)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("run", help="the real-time loop (default: the embedded emulated rig)",
                       epilog=PROFILES_HELP + REFERENCES_HELP + FAULTS_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_bus_options(p, "the embedded emulated rig; a real bus only when named")
    p.add_argument("--config", metavar="F", help="TOML configuration file")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--profile", metavar="P", help="open-loop voltage profile")
    src.add_argument("--controller", choices=("none", "pid"), help="closed-loop controller")
    p.add_argument("--reference", metavar="R", help="angle reference profile for --controller")
    p.add_argument("--duration", type=_positive_float, metavar="S", help="seconds")
    p.add_argument("--rate", type=_positive_float, metavar="HZ", help="sample rate, 100-2000 Hz")
    p.add_argument("--estimator", choices=("paper", "coupled"), help="state estimator")
    p.add_argument("--lockstep", action="store_true",
                   help="deterministic, faster than real time (the rig advances per command)")
    p.add_argument("--log", metavar="FILE.mcap", help="log file (default: runs/<time>.mcap)")
    p.add_argument("--faults", metavar="SPEC",
                   help="faults for the embedded emulated rig (below)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --log file")
    p.add_argument("-q", "--quiet", action="store_true", help="no live status line")
    p.add_argument("--live", nargs="?", const=DEFAULT_ADDRESS, dest="live_view",
                   metavar="HOST:PORT",
                   help="serve the run over the Foxglove WebSocket protocol (default "
                        f"{DEFAULT_ADDRESS}: this machine only; another host only when named)")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("emulate", help="the emulated rig on a bus, until stopped",
                       epilog=FAULTS_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_bus_options(p, "none: name one, or --slcan-pty")
    p.add_argument("--slcan-pty", action="store_true",
                   help="serve SLCAN on a new pseudo-terminal and print its path")
    p.add_argument("--config", metavar="F", help="TOML configuration file")
    p.add_argument("--lockstep", action="store_true", help="always run in lockstep")
    p.add_argument("--faults", metavar="SPEC", help="faults to inject (below)")
    p.add_argument("--rate", type=_positive_float, metavar="HZ", help="sample rate, 100-2000 Hz")
    p.add_argument("--live", nargs="?", const=DEFAULT_ADDRESS, dest="live_view",
                   metavar="HOST:PORT",
                   help="serve the rig (its truth, samples, applied commands, frames, events) "
                        f"over the Foxglove WebSocket protocol (default {DEFAULT_ADDRESS}: this "
                        "machine only; another host only when named)")
    p.set_defaults(func=_cmd_emulate)

    p = sub.add_parser("review", help="summarise (and plot) a run's MCAP log")
    p.add_argument("file", metavar="FILE.mcap", help="the log")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--plot", metavar="FILE.png", help="also draw the review figure")
    p.add_argument("--force", action="store_true", help="overwrite an existing --plot file")
    p.set_defaults(func=_cmd_review)

    p = sub.add_parser("replay", help="re-run an estimator offline over a run's log")
    p.add_argument("file", metavar="FILE.mcap", help="the log")
    p.add_argument("--estimator", choices=("paper", "coupled"),
                   help="the estimator to replay (default: the run's)")
    p.add_argument("--out", metavar="FILE.mcap", help="write a log with the replayed estimates")
    p.add_argument("--force", action="store_true",
                   help="overwrite an existing --out file (never the input)")
    p.set_defaults(func=_cmd_replay)

    p = sub.add_parser("study", help="many runs from a study file, on Dask (resumable)")
    p.add_argument("file", metavar="FILE.toml", help="the study file (see studies/)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="a running Dask scheduler (default: a local cluster of processes)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="worker processes of the local cluster (default: one per CPU)")
    p.add_argument("--out", metavar="DIR",
                   help="the table's directory, resumed if it holds one "
                        "(default: runs/study-NAME)")
    p.set_defaults(func=_cmd_study)

    p = sub.add_parser("export", help="a run's log for other tools: CAN frames or signals")
    p.add_argument("file", metavar="LOG.mcap", help="the log")
    p.add_argument("--to", required=True, metavar="FILE",
                   help="FILE.log (candump), .asc, .blf, .mf4: the CAN frames; "
                        "FILE.csv, .parquet: the signals and events")
    p.add_argument("--force", action="store_true",
                   help="overwrite an existing --to file (never the input)")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("identify", help="fit the plant's parameters to logs (docs/IDENTIFY.md)")
    p.add_argument("logs", nargs="+", metavar="LOG.mcap", help="the logs (e.g. of --profile ident)")
    p.add_argument("--params", metavar="NAME,...",
                   help="the parameters to fit (default: h0,h2,A_s,A_f,M_s,M_f,k_s)")
    p.add_argument("--out", metavar="FILE.toml",
                   help="write the configuration with the fitted values (for run --config)")
    p.add_argument("--plot", metavar="FILE.png", help="draw the encoder against the fit")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--starts", type=int, default=3, metavar="N",
                   help="least-squares starts (default 3)")
    p.add_argument("--jobs", type=int, metavar="N",
                   help="worker processes for the finite differences (default: one per CPU)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="evaluate on a running Dask scheduler's workers instead (as study's)")
    p.add_argument("--force", action="store_true",
                   help="overwrite existing --out / --plot files (never an input)")
    p.set_defaults(func=_cmd_identify)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code.

    SIGINT and SIGTERM end a command with one line and 128 + the signal (a run's loop handles
    them itself and stops at 0 V); an output file is then not left half-written. A reader
    that closes our stdout early (``| head``) is not an error of the command.
    """
    command = "?"
    try:
        with outputs.raise_on_signals():
            args = build_parser().parse_args(argv)
            command = args.command
            return args.func(args)
    except InputError as exc:
        text = str(exc)     # the library names its command too: said once
        print(f"sma-hil {command}: {text.removeprefix(f'{command}: ')}", file=sys.stderr)
        return 2
    except outputs.Interrupted as exc:
        print(f"sma-hil {command}: interrupted by {exc}", file=sys.stderr)
        return 128 + exc.signum
    except BrokenPipeError:
        _stdout_gone()
        return 0


def _stdout_gone() -> None:
    """The reader of stdout went away: nothing more can be printed there, and Python's own
    flush at exit would fail again; stdout goes to /dev/null."""
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
