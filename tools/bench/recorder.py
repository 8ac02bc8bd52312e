"""Recorder and review speed: hand-off cost on the cycle, write throughput, review of a long log.

Prints, each a median over repeats:

- hand-off: microseconds per message handed off as the loop hands a 1 kHz cycle over (the
  received frame; :meth:`Recorder.cycle`: encoder, command, sent frame, ekf, timing; then the
  truth: 7 messages in 3 calls) in a burst, with the recorder never started (the calls only
  append) and with its writer process running (every 256th message pickles a batch and writes
  it to the pipe: the cost the cycle really pays, amortised);
- cycle jitter: how late a 1 kHz loop that hands its cycle over wakes up, with and without a
  recorder writing, at python's default GIL switch interval and at 0.5 ms, and what the cycle's
  hand-off costs there (p50, p99, max of the cycle's 3 calls: the batch writes are the
  spikes);
- throughput: messages per second through the Recorder (start, hand-off, pipe, writer process,
  close) against a plain mcap writer loop doing the same JSON serialisation, side by side;
- writer: messages per second through the writer's own loop (unpickle, JSON, mcap, in this
  process: no pipe, no scheduling), with and without the review figures it keeps
  (:class:`sma_hil.log.summary.Figures`), interleaved, and the figures' final summary;
- end of run: a --run-s lockstep ``sma-hil run`` (the embedded rig, the coupled EKF):
  ``Recorder.close()`` (the writer finishes the file and passes its figures back) against
  ``read_log`` + ``summarize`` of the file, what the run's summary cost before the writer
  kept the figures; the two are checked equal;
- review: ``read_log`` + ``summarize`` (and the plot) of a generated --minutes long 1 kHz log,
  in messages/s and cycles/s. Targets: hand-off under 5 us; a 10-minute log under 60 s;
- compression: the messages of a --run-s lockstep run's log written again with the mcap
  library at each chunk size and compression (zstd, lz4, none): the file's size, the writer's
  cost (add_message and finish, us a message: what the choice changes of the writer's ~11 us,
  the JSON being the same bytes each way) and the review's (``read_log`` + ``summarize``, s),
  both in this process's CPU time (the machine is shared: wall time counts the others' work);
  medians over --repeats, the files written and read interleaved.

- live: the writer's loop (as in "writer", figures kept) without a live view, with one that
  no client watches, and with one that a client (its own process) takes every message from;
  the writer process's CPU time a message (its server's threads included), interleaved.

    python tools/bench/recorder.py [--minutes M] [--repeats R] [--run-s S] [--only SECTION ...]
"""

from __future__ import annotations

import argparse
import gc
import io
import json
import math
import pickle
import statistics
import sys
import tempfile
import time
from pathlib import Path

import benchkit
import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from sma_hil import config
from sma_hil.log import pipe, reader, review, writer
from sma_hil.log.recorder import Recorder
from sma_hil.log.schema import (
    COMMAND,
    EKF,
    ENCODER,
    FRAME,
    TIMING,
    TOPIC_NAMES,
    TOPICS,
    TRUTH,
    encode_message,
    schema_of,
)
from sma_hil.runtime import session

CONFIG_TOML = config.dumps(config.Config())
MESSAGES_PER_CYCLE = 7


def _cycles(n: int, seed: int = 0) -> list[tuple]:
    """``n`` cycles of plausible values: (t_ns, k, theta, omega, sigma, temp, v, lat, nis)."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    theta = 0.5 * np.sin(k * 1e-3) + rng.normal(0, 1e-3, n)
    return list(zip((k * 1_000_000).tolist(), k.tolist(), theta.tolist(),
                    np.cos(k * 1e-3).tolist(), (100 + 50 * np.sin(k * 2e-4)).tolist(),
                    (20 + 60 * np.abs(np.sin(k * 1e-4))).tolist(), (6 + 3 * np.sin(k)).tolist(),
                    rng.lognormal(4.0, 0.3, n).tolist(), rng.chisquare(1, n).tolist(),
                    strict=True))


def _hand_over(rec: Recorder, cycles: list[tuple]) -> None:
    rx, tx = b"\x01\x02\x03\x04\x05\x06\x07\x08", b"\x10\x20\x30\x40"
    for t, k, th, om, sig, temp, v, lat, nis in cycles:
        rec.frame(t, 0x101, rx, "rx")
        rec.cycle(t, k, int(th * 1273.2), th, k * 1000, v * v / 144.0, v, math.nan, 0x201, tx,
                  (th, om, sig, temp, 1e-7, 1e-3, 4.0, 2.0, 1e-4, nis), k, lat, 1000.0,
                  lat > 900.0)
        rec.truth(t, k, th - 1e-4 * nis, om, sig, temp, 0.5, 0.03)


def _tuples(cycles: list[tuple]) -> list[tuple]:
    """The hand-off tuples of :func:`_hand_over`, as the recorder passes them to its writer."""
    rx, tx = b"\x01\x02\x03\x04\x05\x06\x07\x08", b"\x10\x20\x30\x40"
    out = []
    for t, k, th, om, sig, temp, v, lat, nis in cycles:
        out += [(FRAME, t, 0x101, rx, "rx"), (ENCODER, t, k, int(th * 1273.2), th, k * 1000),
                (COMMAND, t, k, v * v / 144.0, v, math.nan), (FRAME, t, 0x201, tx, "tx"),
                (EKF, t, k, (th, om, sig, temp, 1e-7, 1e-3, 4.0, 2.0, 1e-4, nis)),
                (TIMING, t, k, lat, 1000.0, lat > 900.0, math.nan, False),
                (TRUTH, t, k, th - 1e-4 * nis, om, sig, temp, 0.5, 0.03)]
    return out


def _plain_writer(path: Path, cycles: list[tuple], chunk_size: int) -> None:
    """The same messages through mcap's Writer directly, on this thread, no queue."""
    rx, tx = b"\x01\x02\x03\x04\x05\x06\x07\x08", b"\x10\x20\x30\x40"
    with path.open("wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                   enable_data_crcs=True)
        w.start()
        ids = {}
        for topic in TOPICS:
            sid = w.register_schema(TOPICS[topic][0], "jsonschema",
                                    json.dumps(schema_of(topic)).encode())
            ids[topic] = w.register_channel(topic, "json", sid)
        f, e, c, ek, tr, ti = (ids[x] for x in ("/can/frames", "/rig/encoder", "/rig/command",
                                                 "/ekf/state", "/plant/truth", "/loop/timing"))
        add = w.add_message
        for t, k, th, om, sig, temp, v, lat, nis in cycles:
            add(f, t, encode_message("/can/frames", 0x101, rx, "rx"), t, k)
            add(e, t, encode_message("/rig/encoder", k, int(th * 1273.2), th, k * 1000), t, k)
            add(c, t, encode_message("/rig/command", k, v * v / 144.0, v, math.nan), t, k)
            add(f, t, encode_message("/can/frames", 0x201, tx, "tx"), t, k)
            add(ek, t, encode_message("/ekf/state", k, (th, om, sig, temp, 1e-7, 1e-3, 4.0, 2.0,
                                                         1e-4, nis)), t, k)
            add(ti, t, encode_message("/loop/timing", k, lat, 1000.0, lat > 900.0), t, k)
            add(tr, t, encode_message("/plant/truth", k, th - 1e-4 * nis, om, sig, temp, 0.5,
                                      0.03), t, k)
        w.finish()


def bench_handoff(tmp: Path, repeats: int, n: int = 20000) -> tuple[list[float], list[float]]:
    """us per message handed off: recorder never started, and its writer process running."""
    cycles = _cycles(n)
    idle, running = [], []
    for r in range(repeats):
        rec = Recorder(tmp / "idle.mcap", config_toml="", bus="bench", queue_size=10 * n)
        t0 = time.perf_counter()
        _hand_over(rec, cycles)
        idle.append((time.perf_counter() - t0) / (n * MESSAGES_PER_CYCLE) * 1e6)
        rec = Recorder(tmp / f"run{r}.mcap", config_toml="", bus="bench", queue_size=10 * n)
        rec.start()
        t0 = time.perf_counter()
        _hand_over(rec, cycles)
        running.append((time.perf_counter() - t0) / (n * MESSAGES_PER_CYCLE) * 1e6)
        rec.close()
    return idle, running


def bench_jitter(tmp: Path, seconds: float, with_recorder: bool,
                 switch_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Wake-up lateness (us) of a 1 kHz loop that hands its cycle to a recorder, and the time
    (us) each cycle's hand-off took."""
    n = int(seconds * 1000)
    cycles = _cycles(n)
    old = sys.getswitchinterval()
    sys.setswitchinterval(switch_s)
    rec = Recorder(tmp / "jitter.mcap", config_toml="", bus="bench", queue_size=10 * n)
    if with_recorder:
        rec.start()
    late = np.empty(n)
    cost = np.empty(n)
    try:
        t_next = time.perf_counter()
        for i, cyc in enumerate(cycles):
            t_next += 0.001
            dt = t_next - time.perf_counter()
            if dt > 0:
                time.sleep(dt)       # blocks with the GIL released, as the loop's recv does
            t0 = time.perf_counter()
            late[i] = (t0 - t_next) * 1e6
            _hand_over(rec, [cyc])
            cost[i] = (time.perf_counter() - t0) * 1e6
    finally:
        rec.close()
        sys.setswitchinterval(old)
    return late, cost


def bench_throughput(tmp: Path, repeats: int, n: int = 30000) -> tuple[list[float], list[float]]:
    """messages/s: Recorder (hand-off to close) and the plain writer loop, interleaved."""
    cycles = _cycles(n)
    rec_rates, plain_rates = [], []
    for r in range(repeats):
        t0 = time.perf_counter()
        rec = Recorder(tmp / f"tp{r}.mcap", config_toml=CONFIG_TOML, bus="bench",
                       blocking=True)
        rec.start()
        _hand_over(rec, cycles)
        stats = rec.close()
        rec_rates.append(stats.total_written / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        _plain_writer(tmp / f"plain{r}.mcap", cycles, 262144)
        plain_rates.append(n * MESSAGES_PER_CYCLE / (time.perf_counter() - t0))
    return rec_rates, plain_rates


def bench_writer(tmp: Path, repeats: int, n: int = 30000) -> tuple[dict[bool, list[float]],
                                                                   list[float]]:
    """messages/s through the writer's loop without and with its figures (interleaved, the
    order swapped each repeat), and the seconds of the figures' final summary."""
    items = _tuples(_cycles(n))
    batch = 256                     # the recorder's batch: a frame per 256 hand-offs
    frames = [(pickle.dumps((items[a:a + batch], (0,) * len(TOPIC_NAMES), 0,
                             a + batch >= len(items)), pipe.PICKLE_PROTOCOL),
               len(items[a:a + batch])) for a in range(0, len(items), batch)]
    n_items = len(items)
    del items
    gc.collect()
    gc.freeze()             # as in the writer's process: the collector scans only new objects
    rates: dict[bool, list[float]] = {False: [], True: []}
    summary_s = []
    try:
        for r in range(repeats):
            for keep in (False, True) if r % 2 else (True, False):
                w = writer.FileWriter({"path": str(tmp / f"writer{r}{keep}.mcap"),
                                       "config_toml": CONFIG_TOML, "bus": "bench",
                                       "attachments": {}, "chunk_size_bytes": 262144,
                                       "flush_interval_s": 1.0, "can_frames": True})
                assert w.open() is None
                if keep:
                    w.keep_figures()
                t0 = time.perf_counter()
                for payload, count in frames:
                    w.batch(payload, count)
                w.finish(None)
                rates[keep].append(n_items / (time.perf_counter() - t0))
                if keep:
                    t0 = time.perf_counter()
                    figures = w.final_figures()
                    summary_s.append(time.perf_counter() - t0)
                    assert figures is not None and figures["cycles"] == n
    finally:
        gc.unfreeze()
    return rates, summary_s


def bench_end_of_run(tmp: Path, repeats: int, seconds: float) -> tuple[list[float],
                                                                       list[float], int, int]:
    """A lockstep run's ``Recorder.close()`` and ``read_log`` + ``summarize`` of its log, s;
    and the log's messages and bytes."""
    close_s, review_s = [], []
    cfg = config.Config()
    for r in range(repeats):
        opts = session.RunOptions(lockstep=True, duration_s=seconds,
                                  log=str(tmp / f"end{r}.mcap"))
        with session.Run(cfg, opts, out=io.StringIO()) as run:
            rec = run.recorder
            assert rec is not None
            close = rec.close
            took: list[float] = []

            def timed_close(*args, close=close, took=took):
                t0 = time.perf_counter()
                stats = close(*args)
                took.append(time.perf_counter() - t0)
                return stats

            # this instance's close(), as execute() calls it: the benchmark's probe
            rec.close = timed_close  # type: ignore[method-assign]
            outcome = run.execute()
        close_s.append(took[0])
        t0 = time.perf_counter()
        log = reader.read_log(outcome.log_path)
        summary = review.summarize(log)
        review_s.append(time.perf_counter() - t0)
        assert rec.figures == summary, "the writer's figures are not the file's"
    return close_s, review_s, log.messages, outcome.log_path.stat().st_size


def _section_handoff(tmp: Path, args: argparse.Namespace) -> None:
    idle, running = bench_handoff(tmp, args.repeats)
    print(f"hand-off, us per message ({MESSAGES_PER_CYCLE} a cycle in 3 calls, {args.repeats} x "
          "20000 cycles; target < 5 us)")
    print(f"  not started:    median {statistics.median(idle):.3f}  max {max(idle):.3f}")
    print(f"  writer running: median {statistics.median(running):.3f}  "
          f"max {max(running):.3f}")


def _section_jitter(tmp: Path, args: argparse.Namespace) -> None:
    print(f"1 kHz loop wake-up lateness, us ({args.jitter_s:g} s each; hand-off included)")
    for switch in (sys.getswitchinterval(), 0.0005):
        for with_rec in (False, True):
            late, cost = bench_jitter(tmp, args.jitter_s, with_rec, switch)
            p50, p99, p999 = np.percentile(late, [50, 99, 99.9])
            c50, c99 = np.percentile(cost, [50, 99])
            print(f"  switch interval {switch * 1e3:.1f} ms, recorder "
                  f"{'writing' if with_rec else 'absent '}: p50 {p50:6.1f}  p99 {p99:7.1f}"
                  f"  p99.9 {p999:7.1f}  max {late.max():7.1f};  hand-off per cycle p50 "
                  f"{c50:.1f}  p99 {c99:.1f}  max {cost.max():.1f}")


def _section_throughput(tmp: Path, args: argparse.Namespace) -> None:
    rec_rates, plain_rates = bench_throughput(tmp, max(3, args.repeats // 2 + 1))
    rr, pr = statistics.median(rec_rates), statistics.median(plain_rates)
    print(f"write throughput, messages/s ({len(rec_rates)} x 30000 cycles, side by side)")
    print(f"  Recorder (pipe + writer process): median {rr:,.0f}")
    print(f"  plain mcap writer loop:           median {pr:,.0f}")
    print(f"  ratio Recorder / plain: {rr / pr:.2f}   (1 kHz needs "
          f"{1000 * MESSAGES_PER_CYCLE:,} messages/s: headroom {rr / 7000:.0f}x)")


def _section_writer(tmp: Path, args: argparse.Namespace) -> None:
    repeats = max(3, args.repeats)
    rates, summary_s = bench_writer(tmp, repeats)
    without, with_ = statistics.median(rates[False]), statistics.median(rates[True])
    print(f"writer loop, messages/s ({repeats} x 30000 cycles each way, interleaved)")
    print(f"  without figures: median {without:,.0f}")
    print(f"  with figures:    median {with_:,.0f}")
    print(f"  ratio with / without: {with_ / without:.3f};  final summary: median "
          f"{statistics.median(summary_s) * 1e3:.1f} ms")


def _section_end_of_run(tmp: Path, args: argparse.Namespace) -> None:
    repeats = 3
    close_s, review_s, messages, size = bench_end_of_run(tmp, repeats, args.run_s)
    c, r = statistics.median(close_s), statistics.median(review_s)
    print(f"end of a {args.run_s:g} s lockstep run ({messages:,} messages, {size / 1e6:.0f} "
          f"MB; medians of {repeats})")
    print(f"  Recorder.close(), the file finished and its figures back: {c:.3f} s")
    print(f"  read_log + summarize of the file (the summary before):     {r:.3f} s")
    print(f"  end-of-run wait before (close, then read back) / after (close): "
          f"{c + r:.2f} s / {c:.2f} s = {(c + r) / c:.1f}x")


def _section_review(tmp: Path, args: argparse.Namespace) -> None:
    cycles_n = int(args.minutes * 60 * 1000)
    path = tmp / "long.mcap"
    t0 = time.perf_counter()
    with Recorder(path, config_toml=CONFIG_TOML, bus="bench", blocking=True) as rec:
        for start in range(0, cycles_n, 50000):
            _hand_over(rec, _cycles(min(50000, cycles_n - start), seed=start))
    gen_s = time.perf_counter() - t0
    messages = rec.stats.total_written
    size_mb = path.stat().st_size / 1e6
    print(f"review of a {args.minutes:g}-minute 1 kHz log: {cycles_n:,} cycles, "
          f"{messages:,} messages, {size_mb:.0f} MB (recorded in {gen_s:.1f} s, "
          f"{messages / gen_s:,.0f} messages/s)")
    t0 = time.perf_counter()
    log = reader.read_log(path)
    figures = review.summarize(log)
    review_s = time.perf_counter() - t0
    assert figures["cycles"] == cycles_n and log.messages == messages
    assert rec.figures == figures, "the writer's figures are not the file's"
    print(f"  read_log + summarize: {review_s:.1f} s  ({messages / review_s:,.0f} "
          f"messages/s, {cycles_n / review_s:,.0f} cycles/s; target < 60 s)")
    from sma_hil.log.plot import plot

    t0 = time.perf_counter()
    plot(log, figures, tmp / "long.png")
    print(f"  plot: {time.perf_counter() - t0:.1f} s")
    assert math.isfinite(figures["latency_us"]["p50"])


CHUNK_SIZES = (65536, 262144, 1 << 20, 4 << 20)
COMPRESSIONS = (CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE)


def _rewrite(source: Path, dest: Path, records: list[tuple[int, int, bytes]],
             chunk_size: int, compression: CompressionType) -> float:
    """Write ``records`` ((channel id, log time, data), the file's order) with ``source``'s
    schemas, channels and metadata into ``dest``; the seconds the messages and finish took."""
    with source.open("rb") as fh:
        rd = make_reader(fh)
        summary = rd.get_summary()
        metadata = list(rd.iter_metadata())
    assert summary is not None
    with dest.open("wb") as out:
        w = Writer(out, chunk_size=chunk_size, compression=compression, enable_data_crcs=True)
        w.start()
        ids = {}
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            ids[channel.id] = w.register_channel(
                channel.topic, channel.message_encoding,
                w.register_schema(schema.name, schema.encoding, schema.data))
        for m in metadata:
            w.add_metadata(m.name, dict(m.metadata))
        seq = [0] * (max(ids) + 1)
        add = w.add_message
        t0 = time.process_time()
        for channel_id, t, data in records:
            add(ids[channel_id], t, data, t, seq[channel_id])
        w.finish()
        return time.process_time() - t0


def bench_compression(tmp: Path, repeats: int, seconds: float) -> tuple[
        dict[tuple[int, str], dict[str, list[float]]], int]:
    """Per (chunk size, compression): the file's bytes, write and review CPU s of each repeat;
    and the messages of the run's log."""
    log_path = tmp / "compression-run.mcap"
    session.execute(config.Config(),
                    session.RunOptions(lockstep=True, duration_s=seconds, log=str(log_path)))
    with log_path.open("rb") as fh:
        records = [(c.id, m.log_time, m.data)
                   for _s, c, m in make_reader(fh).iter_messages(log_time_order=False)]
    out: dict[tuple[int, str], dict[str, list[float]]] = {
        (size, comp.name.lower()): {"bytes": [], "write_s": [], "review_s": []}
        for size in CHUNK_SIZES for comp in COMPRESSIONS}
    combos = [(size, comp) for size in CHUNK_SIZES for comp in COMPRESSIONS]
    for r in range(repeats):
        for size, comp in combos if r % 2 == 0 else combos[::-1]:
            cell = out[(size, comp.name.lower())]
            dest = tmp / f"c{size}{comp.name}.mcap"
            cell["write_s"].append(_rewrite(log_path, dest, records, size, comp))
            cell["bytes"].append(dest.stat().st_size)
            t0 = time.process_time()
            log = reader.read_log(dest)
            review.summarize(log)
            cell["review_s"].append(time.process_time() - t0)
            dest.unlink()
    return out, len(records)


def _section_compression(tmp: Path, args: argparse.Namespace) -> None:
    repeats = max(3, args.repeats)
    cells, messages = bench_compression(tmp, repeats, args.run_s)
    print(f"chunk size and compression: the messages of a {args.run_s:g} s lockstep run "
          f"({messages:,}) written again ({repeats} repeats, medians)")
    print("  chunk     compression    MB   MB/min  write CPU us/msg  review CPU s")
    for (size, comp), cell in cells.items():
        mb = statistics.median(cell["bytes"]) / 1e6
        print(f"  {size // 1024:5d} kB  {comp:11s} {mb:6.1f}  {mb * 60 / args.run_s:6.1f}"
              f"  {statistics.median(cell['write_s']) / messages * 1e6:16.2f}"
              f"  {statistics.median(cell['review_s']):12.2f}")


LIVE_MODES = ("no live view", "live, no client", "live, a client taking all")


def bench_live(tmp: Path, repeats: int, n: int = 20000) -> dict[str, list[float]]:
    """The writer's CPU us a message in each of :data:`LIVE_MODES`, interleaved."""
    items = _tuples(_cycles(n))
    frames = [(pickle.dumps((items[a:a + 256], (0,) * len(TOPIC_NAMES), 0,
                             a + 256 >= len(items)), pipe.PICKLE_PROTOCOL),
               len(items[a:a + 256])) for a in range(0, len(items), 256)]
    out: dict[str, list[float]] = {m: [] for m in LIVE_MODES}
    for r in range(repeats):
        for mode in LIVE_MODES if r % 2 == 0 else LIVE_MODES[::-1]:
            w = writer.FileWriter({"path": str(tmp / "live.mcap"), "config_toml": CONFIG_TOML,
                                   "bus": "bench", "attachments": {}, "chunk_size_bytes": 262144,
                                   "flush_interval_s": 1.0, "can_frames": True,
                                   "live": None if mode == LIVE_MODES[0] else ("127.0.0.1", 0)})
            assert w.start_live() is None and w.open() is None
            w.keep_figures()
            client = None
            if mode == LIVE_MODES[2]:
                assert w.live is not None
                client = benchkit.start_client(w.live.port)
                assert client.stdout is not None and client.stdout.readline() == "subscribed\n"
            t0 = time.process_time()
            for payload, count in frames:
                w.batch(payload, count)
            w.finish(None)
            out[mode].append((time.process_time() - t0) / len(items) * 1e6)
            if client is not None:
                client.kill()
                client.wait()
    return out


def _section_live(tmp: Path, args: argparse.Namespace) -> None:
    repeats = max(3, args.repeats)
    got = bench_live(tmp, repeats)
    base = statistics.median(got[LIVE_MODES[0]])
    print(f"the writer with a live view, CPU us a message ({repeats} x 20000 cycles each way, "
          "interleaved; the server's threads included)")
    for mode, values in got.items():
        m = statistics.median(values)
        print(f"  {mode:26s} median {m:6.2f}  ({m / base:.3f}x without)")


def main() -> None:
    sections = {"handoff": _section_handoff, "jitter": _section_jitter,
                "throughput": _section_throughput, "writer": _section_writer,
                "end-of-run": _section_end_of_run, "review": _section_review,
                "compression": _section_compression, "live": _section_live}
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the review log")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--jitter-s", type=float, default=3.0, help="seconds per jitter run")
    ap.add_argument("--run-s", type=float, default=60.0, help="length of the end-of-run run")
    ap.add_argument("--only", nargs="+", choices=list(sections), default=list(sections),
                    help="the sections to run")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        for name in args.only:
            sections[name](Path(d), args)


if __name__ == "__main__":
    main()
