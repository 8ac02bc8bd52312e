"""The fault matrix in-process: every injected fault on a real run of the loop against the
embedded emulated rig over python-can's virtual bus (lockstep, and real time where the fault is
about time), asserted on the run's exit code, its log (an event per detection, the counts in
``review.summary``) and the commands it put on the wire. docs/RELIABILITY.md is the table.

Frame faults are checked against :mod:`reception`, which works out from PROTOCOL.md alone which
frames the host must take and reject. Cases tests/test_loop.py already makes (each trip cause
once, signals on the embedded rig, the controller's output clamp) are not repeated here.
"""

from __future__ import annotations

import re

import pytest
import reception
from runs import CFG, assert_safe, event_seq, events_of, injected, rejected_reasons, run

from sma_hil import review

#: A rig that starts hot, so under 9 V the arm rises through 0.9 rad in 3 s: the estimator has
#: motion to track and a lost or wrong sample matters.
HOT = CFG.replace(plant={"temp0_C": 70.0})
MOVING = {"profile": "constant:volts=9", "duration_s": 3.0}
END_SEQ = 3000
#: Real-time cases widen the watchdog and the encoder timeout so that a scheduling stall on a
#: shared 2-core CI machine does not end a run whose subject is something else; the timeouts
#: have their own cases.
HOT_RT = HOT.replace(emulator={"watchdog_s": 0.5}, safety={"encoder_timeout_s": 0.5})


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The same run without faults: the reference for the estimator's figures and the truth."""
    outcome, topics = run(tmp_path_factory.mktemp("clean"), HOT, lockstep=True, **MOVING)
    assert outcome.exit_code == 0 and outcome.stats.cycles == END_SEQ + 1
    summary = review.summary(outcome.log_path)
    summary["truth_temp_C"] = {m["seq"]: m["temp_C"] for m in topics["/plant/truth"]}
    return summary


FRAME_FAULTS = {
    "drop 1%": "drop=0.01,seed=1",
    "drop 10%": "drop=0.1,seed=2",
    "delay 10% by 2 periods": "delay=0.1,delay_periods=2,seed=3",
    "duplicate 5%": "duplicate=0.05,seed=4",
    "reorder 5%": "reorder=0.05,seed=5",
    "corrupt 5%": "corrupt=0.05,seed=6",
    "replay 2% age 5 (counter stale)": "replay=0.02,replay_age=5,seed=7",
    "replay 2% age 10 (counter skipped, seq stale)": "replay=0.02,replay_age=10,seed=8",
    "replay 2% age 15 (counter in order, seq stale)": "replay=0.02,replay_age=15,seed=9",
    "replay 2% age 16 (counter repeated)": "replay=0.02,replay_age=16,seed=10",
    "everything at once": "drop=0.03,delay=0.03,duplicate=0.03,reorder=0.03,corrupt=0.03,"
                          "replay=0.03,seed=11",
}


def check_frame_fault_run(outcome, topics, spec: str, clean: dict | None) -> None:
    """The run took exactly the frames PROTOCOL.md says, logged every rejection and gap, and
    carried on (exit 0, no trip) with an estimator as good as without the faults."""
    want = reception.expected(spec, END_SEQ)
    assert outcome.exit_code == 0 and outcome.trip is None, (outcome.trip, outcome.trip_detail)
    seqs = [m["seq"] for m in topics["/rig/encoder"]]
    assert seqs == want.taken
    assert outcome.stats.cycles == len(want.taken)
    assert rejected_reasons(topics) == dict(want.rejected)
    assert outcome.stats.rejected == dict(want.rejected)
    assert outcome.stats.missing_samples == want.missing
    gaps = events_of(topics, "sample_missing")
    assert len(gaps) == want.gaps
    assert sum(int(re.match(r"(\d+) sample", e["message"]).group(1)) for e in gaps) == want.missing
    # the emulator injected what the replayed stream did, plus what it sent after the host's
    # last sample and before the host's stop reached it
    counts = injected(topics)
    for kind, n in want.injected.items():
        assert n <= counts[kind] <= n + 3, (kind, counts)
    summary = review.summary(outcome.log_path)
    assert summary["frames"]["rejected"] == sum(want.rejected.values())
    assert summary["events"].get("sample_missing", 0) == want.gaps
    assert summary["events"].get("trip", 0) == 0
    assert summary["cycles"] == len(want.taken)
    if clean is not None:
        for state in ("theta_rad", "temp_C"):
            assert summary["rms_error"][state] < 1.5 * clean["rms_error"][state], state
        assert summary["nis"]["within_95"] > 0.9 * clean["nis"]["within_95"]
    assert_safe(topics)


@pytest.mark.parametrize("spec", FRAME_FAULTS.values(), ids=FRAME_FAULTS.keys())
def test_frame_faults_lockstep(tmp_path, clean, spec):
    outcome, topics = run(tmp_path, HOT, lockstep=True, faults=spec, **MOVING)
    check_frame_fault_run(outcome, topics, spec, clean)


@pytest.mark.slow
@pytest.mark.parametrize("spec", [FRAME_FAULTS["delay 10% by 2 periods"],
                                  FRAME_FAULTS["reorder 5%"], FRAME_FAULTS["drop 10%"]],
                         ids=["delay", "reorder", "drop"])
def test_frame_faults_real_time(tmp_path, spec):
    outcome, topics = run(tmp_path, HOT_RT, faults=spec, **MOVING)
    check_frame_fault_run(outcome, topics, spec, None)
    rms = review.summary(outcome.log_path)["rms_error"]["theta_rad"]
    assert rms < 5e-4



@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "real time"])
def test_supply_sag_below_the_threshold_trips_at_its_first_sample(tmp_path, lockstep):
    """The rig drives 0 V and flags FAULT in the ENCODER frame of the first sample whose supply
    is below 9.0 V; the host trips rig_fault on that very frame, in both modes (the grace for
    faults that predate the run is counted in rig time, so lockstep is deterministic)."""
    cfg = HOT if lockstep else HOT_RT
    outcome, topics = run(tmp_path, cfg, lockstep=lockstep, faults="sag_at_s=1,sag_for_s=0.5,"
                          "sag_V=8", **MOVING)
    assert outcome.exit_code == 3 and outcome.trip == "rig_fault", outcome.trip_detail
    seqs = [m["seq"] for m in topics["/rig/encoder"]]
    assert seqs == list(range(1001)), "the run did not end on the sample the sag began"
    if lockstep:
        assert event_seq(outcome.log_path, "trip") == [1000]
    assert len(events_of(topics, "trip")) == 1
    (low,) = events_of(topics, "rig_supply_low")
    assert low["message"] == "supply 8.00 V at sample 1000"
    assert injected(topics) == {"sag": 1}
    assert_safe(topics)


def test_supply_sag_above_the_threshold_is_ridden_through(tmp_path, clean):
    """A sag to 9.3 V (above the firmware's 9.0 V limit) is no fault: the wire gets less power
    for a second, the rig keeps running, and the estimator follows the cooler wire."""
    outcome, topics = run(tmp_path, HOT, lockstep=True, faults="sag_at_s=1,sag_for_s=1,"
                          "sag_V=9.3", **MOVING)
    assert outcome.exit_code == 0 and outcome.trip is None
    assert injected(topics) == {"sag": 1}
    kinds = {e["kind"] for e in topics["/events"]}
    assert not kinds & {"rig_supply_low", "rig_fault", "trip", "sample_gated"}
    clean_temp = clean["truth_temp_C"]
    temp = {m["seq"]: m["temp_C"] for m in topics["/plant/truth"]}
    assert all(temp[k] == clean_temp[k] for k in range(1000)), "the sag came early"
    assert temp[2000] < clean_temp[2000] - 1.0, "the sag did not reach the wire"
    summary = review.summary(outcome.log_path)
    assert summary["rms_error"]["temp_C"] < 1.5 * clean["rms_error"]["temp_C"]
    assert summary["rms_error"]["theta_rad"] < 1.5 * clean["rms_error"]["theta_rad"]
    assert_safe(topics)
