"""The run's assembly (:class:`sma_hil.runtime.session.Run`): whatever step fails, what was opened
before it is closed, and the signal handlers come back; a run that completes leaves its buses
shut down and its log closed."""

from __future__ import annotations

import io
import os
import signal
import threading
import time

import can
import pytest
from can.interfaces.virtual import VirtualBus
from support.harness import (
    CFG,
    assert_safe,
    emulate_process,
    events_of,
    wait_until,
    wire_commands,
)
from support.logs import metadata, read_topics

from sma_hil.errors import InputError
from sma_hil.plant import model
from sma_hil.rig import protocol
from sma_hil.rig.buses import virtual_channel
from sma_hil.runtime import session


class TrackedBus(VirtualBus):
    """python-can's virtual bus, telling whether it was shut down."""

    shut = False

    def shutdown(self) -> None:
        self.shut = True
        super().shutdown()


def _pair(channel: str | None = None) -> tuple[TrackedBus, TrackedBus]:
    channel = channel or virtual_channel()
    return TrackedBus(channel=channel), TrackedBus(channel=channel)


def _opts(log: str | None, **kw) -> session.RunOptions:
    return session.RunOptions(log=log, lockstep=True, duration_s=0.5, **kw)


def test_a_log_directory_that_cannot_be_made_closes_the_buses_already_open(tmp_path):
    """The bus is opened before the log's directory is made (a bad bus leaves no empty
    directory behind); when the directory then cannot be made, both buses are shut down and
    the handlers of SIGINT and SIGTERM are the ones from before."""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    host, rig = _pair()
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with pytest.raises(InputError, match="cannot create the log directory"):
        with session.Run(CFG.replace(log={"dir": str(blocker / "logs")}), _opts(None),
                         host_bus=host, rig_bus=rig, out=io.StringIO()):
            pytest.fail("the run was entered")
    assert host.shut and rig.shut
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_a_failure_after_the_recorder_started_still_closes_a_valid_log(tmp_path):
    """An error inside the run (here the rig never answers: the host's bus has nobody on it,
    so the rate agreement times out) closes the log as a valid file and shuts the bus."""
    host, _ = _pair()
    log = tmp_path / "run.mcap"
    cfg = CFG.replace(safety={"encoder_timeout_s": 0.05})
    with session.Run(cfg, _opts(str(log)), host_bus=host, out=io.StringIO()) as run:
        outcome = run.execute()
    assert outcome.exit_code == session.EXIT_TRIPPED, outcome.reason
    assert host.shut
    topics = read_topics(log)               # a valid, closed file (CRCs checked)
    assert not topics["/rig/command"] or topics["/rig/command"][-1]["voltage_V"] == 0.0


def test_a_completed_run_shuts_its_buses_and_its_log_is_whole(tmp_path):
    host, rig = _pair()
    with session.Run(CFG, _opts(str(tmp_path / "run.mcap")), host_bus=host, rig_bus=rig,
                     out=io.StringIO()) as run:
        outcome = run.execute()
        assert not host.shut        # the buses live as long as the run
    assert outcome.exit_code == 0 and outcome.stats.cycles == 501
    assert host.shut and rig.shut
    topics = read_topics(outcome.log_path)
    assert [m["seq"] for m in topics["/rig/encoder"]] == list(range(501))
    assert_safe(topics)


def test_bad_input_is_refused_before_anything_is_sent(tmp_path):
    """Bad input raises before a frame goes out; the buses handed to the run are its own
    from then on, so they are shut down too."""
    channel = virtual_channel()
    host, rig = _pair(channel)
    sniffer = can.Bus(interface="virtual", channel=channel)
    with pytest.raises(InputError, match="log= must end in .mcap"):
        with session.Run(CFG, _opts(str(tmp_path / "run.txt")), host_bus=host, rig_bus=rig):
            pytest.fail("the run was entered")
    assert host.shut and rig.shut
    assert sniffer.recv(0.2) is None
    sniffer.shutdown()
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("options", [
    {"controller": "pid", "reference": "step:theta=0.2,t=0.2"},
    {"profile": "constant:volts=9", "faults": "drop=0.05,corrupt=0.05,replay=0.02,seed=5"},
    {"profile": "constant:volts=9", "faults": "stop_after=300"},          # ends in a trip
    {"estimator": "paper"},
], ids=["pid", "frame faults", "trip", "paper filter"])
def test_the_run_summary_is_the_review_of_its_file(tmp_path, options):
    """The figures the run prints come from the recorder's accumulators, not from reading the
    file back; they are exactly what ``review`` computes from the file."""
    from support.harness import run

    from sma_hil.log import review

    outcome, _ = run(tmp_path, CFG.replace(plant={"temp0_C": 70.0}), lockstep=True,
                     duration_s=1.0, **options)
    assert outcome.figures is not None
    assert outcome.figures == review.summary(outcome.log_path)


def test_the_printed_summary_is_the_review_table(tmp_path, cli):
    log = tmp_path / "run.mcap"
    ran = cli("run", "--lockstep", "--duration", "2", "--log", str(log), "-q", timeout=120)
    reviewed = cli("review", str(log), timeout=120)
    assert ran.returncode == 0 and reviewed.returncode == 0, ran.stderr + reviewed.stderr
    table = reviewed.stdout.strip()
    assert table and table in ran.stdout


def test_the_embedded_rig_runs_its_own_plant_when_given_one(tmp_path):
    """``rig_cfg``: the embedded rig's plant is another wire's (the truth) while the run, its
    estimator and its log's configuration keep theirs. The logged truth is the rig's plant
    stepped under the commands the wire carried, not the run's; the estimator's prediction
    (the run's plant) drifts from it."""
    truth = CFG.replace(heat={"h0_W_per_m2_C": CFG.heat.h0_W_per_m2_C * 1.3},
                        wire={"A_s_C": CFG.wire.A_s_C + 3.0})
    opts = session.RunOptions(log=str(tmp_path / "run.mcap"), lockstep=True, duration_s=3.0,
                              profile="constant:volts=9")
    with session.Run(CFG, opts, rig_cfg=truth, out=io.StringIO()) as run:
        outcome = run.execute()
    assert outcome.exit_code == 0, outcome.reason
    topics = read_topics(outcome.log_path)
    rig = model.Params.from_config(truth)
    volts = {c["answers_seq"]: model.duty_to_volts(rig, c["duty"]) if c["enable"] else 0.0
             for c in wire_commands(topics)}
    logged = [(m["seq"], m["temp_C"]) for m in topics["/plant/truth"]]
    for cfg, equal in ((truth, True), (CFG, False)):
        p = model.Params.from_config(cfg)
        s, replayed = model.initial_state(p), []
        for seq, _ in logged:
            replayed.append((seq, s.temp_C))
            s = model.step(p, s, volts[seq], 1.0 / CFG.loop.rate_Hz)
        assert (replayed == logged) is equal
    assert "h0_W_per_m2_C = 20.0" in metadata(outcome.log_path)["sma_hil"]["config"]


class _WriterHold:
    """Stops the run's log writer (SIGSTOP) once its loop has run ``after_cycles`` cycles and
    lets it go on (SIGCONT) once the loop itself has been held ``hold_s`` (its cycle count still),
    or after 60 s at most, from a thread; :attr:`held_s` is the longest the loop was held. The
    loop goes on until the recorder's pipe (1 MB) is full, which takes a machine-dependent
    time, so the hold is counted from the loop's stall, not from the stop."""

    def __init__(self, run: session.Run, after_cycles: int, hold_s: float) -> None:
        assert run.recorder is not None and run.recorder.writer_pid is not None
        self.run, self.pid = run, run.recorder.writer_pid
        self.after_cycles, self.hold_s = after_cycles, hold_s
        self.held_s = 0.0
        self._thread = threading.Thread(target=self._hold, daemon=True)

    def _cycles(self) -> int:
        assert self.run.loop is not None
        return self.run.loop.stats.cycles

    def _hold(self) -> None:
        wait_until(lambda: self._cycles() >= self.after_cycles, f"{self.after_cycles} cycles",
                   poll_s=0.001)
        os.kill(self.pid, signal.SIGSTOP)
        try:
            end = time.monotonic() + 60.0
            last, since = self._cycles(), time.monotonic()
            while (now := time.monotonic()) < end and self.held_s < self.hold_s:
                if self._cycles() != last:
                    last, since = self._cycles(), now
                self.held_s = max(self.held_s, now - since)
                time.sleep(0.005)   # the subject: a hold of hold_s, measured every 5 ms
        finally:
            os.kill(self.pid, signal.SIGCONT)

    def __enter__(self) -> _WriterHold:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._thread.join(150)


@pytest.mark.slow
def test_an_embedded_lockstep_rig_outlasts_a_stopped_log_writer(tmp_path):
    """The recorder of a lockstep run waits for its writer; a writer stopped for 3 s holds the
    loop's thread, and with it the embedded rig pumped there, for longer than the lockstep
    liveness timeout. The rig cannot outlive its host and keeps no wall-clock watchdog: the
    run completes, every sample logged, with no rig fault."""
    log = tmp_path / "run.mcap"
    opts = session.RunOptions(lockstep=True, duration_s=20.0, log=str(log))
    with session.Run(CFG, opts, out=io.StringIO()) as run:
        with _WriterHold(run, after_cycles=2000, hold_s=3.0) as hold:
            outcome = run.execute()
    assert hold.held_s > 1.5 * protocol.LOCKSTEP_TIMEOUT_S      # the loop was held
    assert outcome.exit_code == 0 and outcome.trip is None, outcome.trip_detail
    assert outcome.log_error is None
    topics = read_topics(log)
    kinds = {e["kind"] for e in topics["/events"]}
    assert not kinds & {"rig_watchdog", "rig_fault", "trip", "queue_overflow"}, kinds
    for topic in ("/rig/encoder", "/rig/command", "/plant/truth"):
        assert [m["seq"] for m in topics[topic]][:20001] == list(range(20001)), topic
    assert_safe(topics)


@pytest.mark.slow
def test_a_lockstep_rig_in_its_own_process_still_trips_on_a_stalled_host(tmp_path):
    """The same stopped writer with the rig in a process of its own (``sma-hil emulate
    --slcan-pty``): its host can die, so its wall-clock watchdog stays and fires while the
    host is held; the host trips on the rig's fault and ends at 0 V."""
    log = tmp_path / "run.mcap"
    with emulate_process("--lockstep") as (_proc, device):
        opts = session.RunOptions(interface="slcan", channel=device, lockstep=True,
                                  duration_s=20.0, log=str(log))
        with session.Run(CFG, opts, out=io.StringIO()) as run:
            with _WriterHold(run, after_cycles=1000, hold_s=3.0) as hold:
                outcome = run.execute()
    assert hold.held_s > 1.5 * protocol.LOCKSTEP_TIMEOUT_S
    assert outcome.exit_code == session.EXIT_TRIPPED and outcome.trip == "rig_fault"
    topics = read_topics(log)
    (trip,) = events_of(topics, "trip")
    assert trip["message"].startswith("rig_fault"), trip
    assert_safe(topics)
