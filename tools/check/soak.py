"""Soak: one simulated hour of ``sma-hil run --lockstep`` on the embedded emulated rig with
random faults drawn from a seed; prints what it tried and what happened.

    python tools/check/soak.py [--minutes 60] [--segment-minutes 10] [--seed 1] [--keep DIR]

The hour is cut into segments, each a run of its own (a trip ends a segment; the next one takes
the remaining time). Each segment draws from the seed: the voltage input (a sinusoid, which
heats on both signs), a rate in [0, 3 %] for every frame fault (drop, delay, duplicate, reorder,
corrupt, replay), a spike rate in [0, 0.2 %], and one rig event at a random time: none, a
shallow supply sag (to 9.2..11.5 V, ridden through), a deep one (to 6..8.9 V: the rig drives
0 V and the host must trip rig_fault on the sag's first sample), or a stuck encoder for
20..200 ms. For each segment it prints the faults injected, the host's detections and the trip,
and checks, from the log alone:

- nothing lost: the log holds exactly what the loop counted (cycles, encoder samples, estimates,
  commands, truth, frames received and sent, one event per rejected frame, per gap and per gated
  sample), sample indices strictly increasing, no queue_overflow or invalid_message event;
- no unsafe command: every command in [0, V_max] in /rig/command and on the wire (each PWM_CMD
  frame the host sent, decoded), the last one 0 V;
- the filter stayed consistent: over the samples it accepted, per minute of rig time, the mean
  NIS (at most 3) and the fraction above the chi-square 99.9 % point (at most 1 %, ten times
  the nominal), the RMS angle error against the truth (at most 1 mrad), every variance finite
  and positive;
- the trip is the one the event calls for: rig_fault on the first sample of a deep sag; none
  otherwise, except estimator_divergence after a stuck encoder resumes.

Lockstep runs about 4x faster than real time here with logging, so the hour takes about a
quarter of an hour, plus about 2.5 s of review per simulated minute. Exit code 0 when every
check passed, 1 otherwise. Never run from the tests.
"""

from __future__ import annotations

import argparse
import io
import json
import random
import re
import shutil
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from sma_hil import config, outputs
from sma_hil.log import reader, review
from sma_hil.rig import protocol
from sma_hil.runtime import session

FRAME_FAULTS = ("drop", "delay", "duplicate", "reorder", "corrupt", "replay")
#: chi-square, 1 dof, 99.9 % point
NIS_999 = 10.828
LIMITS = {"nis_mean": 3.0, "nis_tail": 0.01, "rms_theta_rad": 1e-3}


@dataclass
class Segment:
    """What one segment tried: its voltage input, fault specification and rig event."""

    index: int
    duration_s: float
    profile: str
    faults: str
    event: str
    event_at_s: float = -1.0
    event_for_s: float = 0.0


@dataclass
class Verdict:
    """What happened in one segment and whether each check passed."""

    segment: Segment
    exit_code: int
    trip: str | None
    rig_s: float
    injected: dict[str, int]
    detected: dict[str, int]
    nis: list[tuple[float, float, float, int]] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)


def draw(rng: random.Random, index: int, duration_s: float) -> Segment:
    """The random choices of segment ``index`` (its length ``duration_s``)."""
    rates = {k: round(rng.uniform(0.0, 0.03), 4) for k in FRAME_FAULTS}
    rates["spike"] = round(rng.uniform(0.0, 0.002), 5)
    spec = ",".join(f"{k}={v}" for k, v in rates.items())
    amplitude, omega = round(rng.uniform(6.0, 10.0), 2), round(rng.uniform(0.2, 1.0), 3)
    profile = f"sinusoid:amplitude={amplitude},omega={omega}"
    event = rng.choice(("none", "shallow sag", "deep sag", "stuck encoder"))
    seg = Segment(index, duration_s, profile, spec, event)
    if event != "none":
        seg.event_at_s = round(rng.uniform(1.0, 0.9 * duration_s), 3)
    if event == "shallow sag":
        seg.event_for_s = round(rng.uniform(0.5, 30.0), 3)
        seg.faults += (f",sag_at_s={seg.event_at_s},sag_for_s={seg.event_for_s},"
                       f"sag_V={rng.uniform(9.2, 11.5):.2f}")
    elif event == "deep sag":
        seg.event_for_s = round(rng.uniform(0.5, 5.0), 3)
        seg.faults += (f",sag_at_s={seg.event_at_s},sag_for_s={seg.event_for_s},"
                       f"sag_V={rng.uniform(6.0, 8.9):.2f}")
    elif event == "stuck encoder":
        seg.event_for_s = round(rng.uniform(0.02, 0.2), 3)
        seg.faults += f",stuck_at_s={seg.event_at_s},stuck_for_s={seg.event_for_s}"
    seg.faults += f",seed={rng.randrange(1 << 30)}"
    return seg


def wire_duties(path: Path, codec: protocol.Codec) -> np.ndarray:
    """The duty (0..1) of every PWM_CMD frame the host sent, in order: the log's /can/frames
    decoded by cantools from the DBC (:func:`sma_hil.rig.protocol.decode_logged`)."""
    with open(path, "rb") as fh:
        frames = [json.loads(m.data)
                  for _, _, m in make_reader(fh).iter_messages(topics=["/can/frames"])]
    return np.array([c["duty"] for c in protocol.decode_logged(frames, "PWM_CMD", db=codec.db)])


def _number(pattern: str, message: str) -> int:
    """The number ``pattern``'s group 1 finds at the start of an event's ``message``."""
    m = re.match(pattern, message)
    if m is None:
        raise ValueError(f"an event's message is not of the form {pattern!r}: {message!r}")
    return int(m.group(1))


def check(seg: Segment, outcome: session.RunOutcome, cfg: config.Config,
          codec: protocol.Codec) -> Verdict:
    """Read the segment's log and make every check of the module docstring."""
    log = reader.read_log(outcome.log_path)
    st = outcome.stats
    kinds = Counter(e.kind for e in log.events)
    injected: dict[str, int] = {}
    for e in log.events:
        if e.kind == "faults_injected":
            injected = {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", e.message)}
    reasons = Counter(e.message.split(":", 1)[0] for e in log.events
                      if e.kind == "frame_rejected")
    gaps = [_number(r"(\d+) sample", e.message) for e in log.events
            if e.kind == "sample_missing"]
    gated = [_number(r"sample (\d+):", e.message) for e in log.events
             if e.kind == "sample_gated"]
    detected = {**{f"rejected {k}": v for k, v in sorted(reasons.items())},
                "missing samples": sum(gaps), "gaps": len(gaps), "gated": len(gated)}
    s = log.series
    rig_s = (int(s["/rig/encoder"]["seq"][-1]) + 1) / cfg.loop.rate_Hz if st.cycles else 0.0
    v = Verdict(seg, outcome.exit_code, outcome.trip, rig_s, injected, detected)
    fail = v.failures.append

    # nothing lost
    counts = {"/loop/timing": st.cycles, "/rig/encoder": st.cycles, "/ekf/state": st.cycles,
              "/rig/command": st.cycles + 1, "/plant/truth": st.truth}
    for topic, n in counts.items():
        if len(s[topic]) != n:
            fail(f"{topic}: {len(s[topic])} messages in the log, the loop counted {n}")
    if log.frames != {"rx": st.frames_rx, "tx": st.frames_tx}:
        fail(f"frames in the log {log.frames}, the loop counted rx {st.frames_rx} tx "
             f"{st.frames_tx}")
    if dict(reasons) != st.rejected or sum(gaps) != st.missing_samples or \
            len(gated) != st.gated:
        fail(f"events disagree with the loop's counts: rejected {dict(reasons)} vs "
             f"{st.rejected}, missing {sum(gaps)} vs {st.missing_samples}, gated {len(gated)} "
             f"vs {st.gated}")
    if not np.all(np.diff(s["/rig/encoder"]["seq"]) > 0):
        fail("/rig/encoder sample indices not strictly increasing")
    if not np.array_equal(s["/loop/timing"]["cycle"], np.arange(1, st.cycles + 1)):
        fail("/loop/timing cycles are not 1..N")
    for kind in ("queue_overflow", "invalid_message"):
        if kinds.get(kind):
            fail(f"{kinds[kind]} {kind} events")

    # no unsafe command
    volts = s["/rig/command"]["voltage_V"]
    v_max = cfg.safety.V_max_V
    if not ((volts >= 0.0) & (volts <= v_max)).all() or volts[-1] != 0.0:
        fail(f"a command outside [0, {v_max}] V or a last command not 0 V")
    duties = wire_duties(outcome.log_path, codec)
    duty_max = (v_max / cfg.pwm.V_supply_V) ** 2 + 1e-5
    if len(duties) != len(volts) or not ((duties >= 0) & (duties <= duty_max)).all() or \
            duties[-1] != 0.0:
        fail("a PWM_CMD on the wire outside [0, V_max] or a last one not 0 V")

    # the filter stayed consistent
    ekf = s["/ekf/state"]
    var = ekf["var"]
    if not (np.isfinite(var).all() and (var > 0).all()):
        fail("a variance not finite and positive")
    pairs = review.paired(log)
    accepted = np.isfinite(ekf["nis"]) & ~np.isin(ekf["seq"], gated)
    per_min = int(60 * cfg.loop.rate_Hz)
    err = np.full(len(ekf), np.nan)
    if pairs is not None:
        _, truth, i, j = pairs
        err[i] = ekf["theta_rad"][i] - truth["theta_rad"][j]
    for m in range(int(ekf["seq"][-1]) // per_min + 1):
        win = (ekf["seq"] // per_min == m)
        nis = ekf["nis"][win & accepted]
        e = err[win & accepted]
        e = e[np.isfinite(e)]
        if len(nis) < 100:
            continue
        mean, tail = float(nis.mean()), float((nis > NIS_999).mean())
        rms = float(np.sqrt(np.mean(e * e))) if len(e) else float("nan")
        v.nis.append((mean, tail, rms, len(nis)))
        if mean > LIMITS["nis_mean"] or tail > LIMITS["nis_tail"] or \
                not rms <= LIMITS["rms_theta_rad"]:
            fail(f"minute {m}: NIS mean {mean:.3f}, above 99.9 % {100 * tail:.3f} %, RMS theta "
                 f"{rms:.2e} rad")

    # the trip the event calls for
    dt = 1.0 / cfg.loop.rate_Hz
    enc = s["/rig/encoder"]
    t0 = int(enc.log_time_ns[0]) - int(round(int(enc["seq"][0]) * dt * 1e9))
    trip_seq = [round((e.log_time_ns - t0) * cfg.loop.rate_Hz / 1e9) for e in log.events
                if e.kind == "trip"]
    if seg.event == "deep sag":
        at = round(seg.event_at_s * cfg.loop.rate_Hz)
        if outcome.trip != "rig_fault" or trip_seq != [at]:
            fail(f"deep sag at sample {at}: trip {outcome.trip} at {trip_seq}")
    elif seg.event == "stuck encoder" and outcome.trip is not None:
        at = round(seg.event_at_s * cfg.loop.rate_Hz)
        if outcome.trip != "estimator_divergence" or trip_seq[0] < at:
            fail(f"stuck encoder at sample {at}: trip {outcome.trip} at {trip_seq}")
    elif outcome.trip is not None:
        fail(f"unexpected trip {outcome.trip}: {outcome.trip_detail}")
    if outcome.exit_code != (3 if outcome.trip else 0):
        fail(f"exit code {outcome.exit_code}")
    return v


def report(v: Verdict) -> None:
    seg = v.segment
    print(f"\nsegment {seg.index}: {seg.duration_s / 60:.2f} min asked, {v.rig_s / 60:.2f} min "
          f"run; {seg.profile}; event: {seg.event}"
          + (f" at {seg.event_at_s:g} s for {seg.event_for_s:g} s" if seg.event != "none"
             else ""))
    print(f"  tried:    {seg.faults}")
    print("  injected: " + (", ".join(f"{k} {n}" for k, n in v.injected.items()) or "none"))
    print("  detected: " + ", ".join(f"{k} {n}" for k, n in v.detected.items()))
    print(f"  ended:    exit {v.exit_code}, trip {v.trip or 'none'}")
    if v.nis:
        a = np.array(v.nis)
        print(f"  filter:   per minute over accepted samples: NIS mean {a[:, 0].min():.3f} .. "
              f"{a[:, 0].max():.3f}, above 99.9 % {100 * a[:, 1].max():.4f} % at most, RMS "
              f"theta {a[:, 2].max():.2e} rad at most ({len(a)} minutes)")
    print("  checks:   " + ("all passed" if not v.failures else "FAILED: "
                            + "; ".join(v.failures)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="simulated minutes in total")
    ap.add_argument("--segment-minutes", type=float, default=10.0, help="longest segment")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", metavar="DIR", help="keep the segments' logs in DIR")
    args = ap.parse_args()
    if isinstance(sys.stdout, io.TextIOWrapper):    # each segment as it ends, also into a file
        sys.stdout.reconfigure(line_buffering=True)
    rng = random.Random(args.seed)
    cfg = config.Config()
    codec = protocol.load()
    out_dir = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="sma-hil-soak-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    print(f"soak: {args.minutes:g} simulated minutes in lockstep, segments up to "
          f"{args.segment_minutes:g} min, seed {args.seed}; logs in {out_dir}")
    remaining_s = args.minutes * 60.0
    verdicts: list[Verdict] = []
    t_wall = time.perf_counter()
    try:
        with outputs.progress(remaining_s, "soak (simulated seconds)") as progress:
            _segments(args, rng, cfg, codec, out_dir, remaining_s, verdicts, progress)
    finally:
        if not args.keep:
            shutil.rmtree(out_dir, ignore_errors=True)
    return _totals(verdicts, t_wall)


def _segments(args: argparse.Namespace, rng: random.Random, cfg: config.Config,
              codec: protocol.Codec, out_dir: Path, remaining_s: float, verdicts: list,
              progress) -> None:
    """Run segments until the simulated time is used up, reporting each as it ends."""
    index, total_s = 0, remaining_s
    while remaining_s > 0.5:
        seg = draw(rng, index, min(args.segment_minutes * 60.0, remaining_s))
        t = time.perf_counter()
        outcome = session.execute(cfg, session.RunOptions(
            lockstep=True, duration_s=seg.duration_s, profile=seg.profile, faults=seg.faults,
            log=str(out_dir / f"segment-{index:02d}.mcap")))
        run_s = time.perf_counter() - t
        verdict = check(seg, outcome, cfg, codec)
        report(verdict)
        print(f"  wall:     run {run_s:.0f} s ({verdict.rig_s / run_s:.1f}x real time), "
              f"checks {time.perf_counter() - t - run_s:.0f} s")
        verdicts.append(verdict)
        remaining_s -= max(verdict.rig_s, 1.0)
        progress(total_s - remaining_s)
        index += 1


def _totals(verdicts: list[Verdict], t_wall: float) -> int:
    """Print the soak's totals; the exit code."""
    total: Counter[str] = Counter()
    for v in verdicts:
        total.update(v.injected)
    rig_min = sum(v.rig_s for v in verdicts) / 60
    trips = Counter(v.trip for v in verdicts if v.trip)
    failed = [v.segment.index for v in verdicts if v.failures]
    print(f"\nsoak: {rig_min:.1f} simulated minutes in {len(verdicts)} segments, "
          f"{(time.perf_counter() - t_wall) / 60:.1f} min of wall time")
    print("  injected in total: " + ", ".join(f"{k} {n}" for k, n in sorted(total.items())))
    print("  trips: " + (", ".join(f"{k} {n}" for k, n in trips.items()) or "none"))
    print("  " + ("every check passed" if not failed else f"checks FAILED in segments {failed}"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
