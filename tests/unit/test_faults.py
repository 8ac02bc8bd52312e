"""Fault injection: each kind does what it claims, at its rate within statistical tolerance,
and a seed reproduces the same faults."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest

import sma_hil
from sma_hil.rig.faults import FaultError, FaultSpec, FrameFaults, NoFaults, frame_faults, parse

N = 20000


def payload(k: int) -> bytes:
    return k.to_bytes(4, "little") + b"\x5a\xa5\x00\xff"


def stream(spec: FaultSpec, n: int = N) -> list[list[bytes]]:
    f = FrameFaults(spec)
    return [f.outgoing(k, payload(k)) for k in range(n)]


def within(count: int, rate: float, n: int = N) -> bool:
    return abs(count - n * rate) < 5 * math.sqrt(n * rate * (1 - rate)) + 1


def sent_ids(out: list[list[bytes]]) -> list[int]:
    return [int.from_bytes(p[:4], "little") for frames in out for p in frames]


@pytest.mark.parametrize("rate", [0.01, 0.1])
def test_drop(rate):
    out = stream(parse(f"drop={rate},seed=3"))
    missing = set(range(N)) - set(sent_ids(out))
    assert within(len(missing), rate)
    assert all(len(frames) <= 1 for frames in out)


def test_delay_by_periods():
    out = stream(parse("delay=0.1,delay_periods=2,seed=4"))
    late = [(k, int.from_bytes(p[:4], "little")) for k, frames in enumerate(out) for p in frames
            if int.from_bytes(p[:4], "little") != k]
    assert within(len(late), 0.1, N)
    assert all(k - original == 2 for k, original in late)
    ids = sent_ids(out)
    assert len(set(ids)) == len(ids), "a delayed frame was also sent on time"
    assert set(range(N - 2)) <= set(ids), "a delayed frame was lost"


def test_duplicate():
    out = stream(parse("duplicate=0.05,seed=5"))
    doubles = [frames for frames in out if len(frames) == 2]
    assert within(len(doubles), 0.05)
    assert all(a == b for a, b in doubles)
    assert sorted(set(sent_ids(out))) == list(range(N))


def test_reorder_swaps_with_the_next_frame():
    out = stream(parse("reorder=0.05,seed=6"))
    ids = sent_ids(out)
    swaps = [i for i in range(len(ids) - 1) if ids[i] == ids[i + 1] + 1]
    assert within(len(swaps), 0.05 * 0.95, N)
    assert sorted(ids) == list(range(N))


def test_corrupt_flips_exactly_one_bit():
    out = stream(parse("corrupt=0.02,seed=7"))
    flipped = 0
    for k, frames in enumerate(out):
        diff = int.from_bytes(frames[0], "little") ^ int.from_bytes(payload(k), "little")
        if diff:
            flipped += 1
            assert diff & (diff - 1) == 0, "more than one bit flipped"
    assert within(flipped, 0.02)


def test_replay_resends_an_old_frame():
    out = stream(parse("replay=0.02,replay_age=5,seed=8"))
    replays = [(k, frames[1]) for k, frames in enumerate(out) if len(frames) == 2]
    assert within(len(replays), 0.02)
    assert all(int.from_bytes(p[:4], "little") == k - 5 for k, p in replays)


def test_seed_reproduces_and_differs():
    spec = "drop=0.1,delay=0.05,duplicate=0.02,corrupt=0.02,reorder=0.02,replay=0.01"
    assert stream(parse(spec + ",seed=1"), 3000) == stream(parse(spec + ",seed=1"), 3000)
    assert stream(parse(spec + ",seed=1"), 3000) != stream(parse(spec + ",seed=2"), 3000)


def test_signal_faults():
    f = FrameFaults(parse("spike=0.01,spike_counts=50,stuck_at_s=2,stuck_for_s=0.5,"
                          "sag_at_s=1,sag_for_s=0.25,sag_V=8,cmd_drop=0.1,seed=9"))
    spikes = [f.spike_counts() for _ in range(N)]
    assert set(spikes) <= {0, 50} and within(spikes.count(50), 0.01)
    assert [f.stuck(t) for t in (1.99, 2.0, 2.49, 2.5)] == [False, True, True, False]
    assert [f.supply_V(t, 12.0) for t in (0.99, 1.0, 1.2, 1.25)] == [12.0, 8.0, 8.0, 12.0]
    assert within(sum(f.drop_command() for _ in range(N)), 0.1)


def test_default_seed_comes_from_the_configuration():
    assert parse("drop=0.1", default_seed=42).seed == 42
    assert not parse("").active and parse("drop=0.1").active


@pytest.mark.parametrize("spec", ["drop", "drop=x", "drop=1.5", "bogus=1", "delay_periods=0",
                                  "stop_after=1.5", "sag_V=-1"])
def test_bad_specs_are_one_line(spec):
    with pytest.raises(FaultError) as info:
        parse(spec)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("kind", ["stuck", "sag"])
def test_a_window_is_counted_once_per_entry_by_the_faults(kind):
    """A stuck-encoder or supply-sag window is one injected fault, counted by the faults at the
    window's first sample, also where k * dt - dt rounds below the window's start while
    (k - 1) * dt does not (5.985 s at 1 kHz); a new stream (sample 0 again) entering it again
    counts it again."""
    f = FrameFaults(parse(f"{kind}_at_s=5.985,{kind}_for_s=0.1"))
    dt = 1e-3
    inside = f.stuck if kind == "stuck" else f.sagging
    assert any(inside(k * dt) and inside((k - 1) * dt) and not inside(k * dt - dt)
               for k in range(6200)), "the rounding case is not in the window"

    def sample(k: int) -> None:
        if kind == "stuck":
            assert f.encoder_stuck(k * dt, (k - 1) * dt) == f.stuck(k * dt)
        else:
            f.count_sag(k * dt, (k - 1) * dt)

    for stream in (1, 2):
        for k in range(6200):
            sample(k)
        assert f.counts[kind] == stream
    assert sum(v for name, v in f.counts.items() if name != kind) == 0


def test_nothing_outside_the_faults_writes_their_counts():
    """FrameFaults.counts is written by its own methods only (an assignment to ``.counts[...]``
    or to ``.counts`` anywhere else in the package is a count kept behind the faults' back)."""
    root = Path(sma_hil.__file__).parent
    writers = []
    for path in root.rglob("*.py"):
        if path.name == "faults.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets = (node.targets if isinstance(node, ast.Assign)
                       else [node.target] if isinstance(node, ast.AugAssign | ast.AnnAssign)
                       else [])
            for t in targets:
                t = t.value if isinstance(t, ast.Subscript) else t
                if isinstance(t, ast.Attribute) and t.attr == "counts":
                    writers.append(f"{path.relative_to(root)}:{node.lineno}")
    assert not writers


def test_no_faults_answers_as_the_general_faults_of_an_empty_spec():
    """A spec that injects nothing gets :class:`NoFaults` (the fast answers), which answer
    every question as the general class does for that spec, sample after sample; a spec
    that injects anything (a lone stop_after too) gets the general class."""
    spec = parse("", 7)
    fast, general = frame_faults(spec), FrameFaults(spec)
    assert type(fast) is NoFaults and not spec.active
    for k in range(2000):
        t, t_prev = k * 1e-3, (k - 1) * 1e-3
        assert fast.outgoing(k, payload(k)) == general.outgoing(k, payload(k))
        assert fast.spike_counts() == general.spike_counts()
        assert fast.slip(t) == general.slip(t)
        assert fast.drop_command() == general.drop_command()
        assert fast.encoder_stuck(t, t_prev) == general.encoder_stuck(t, t_prev)
        fast.count_sag(t, t_prev)
        general.count_sag(t, t_prev)
        assert fast.supply_V(t, 12.0) == general.supply_V(t, 12.0)
    assert fast.counts == general.counts and fast.injected() == {} == general.injected()
    for text in ("drop=0.01", "stop_after=10", "sag_at_s=1", "cmd_drop=0.5"):
        assert type(frame_faults(parse(text))) is FrameFaults, text
