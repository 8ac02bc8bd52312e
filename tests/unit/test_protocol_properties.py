"""Property tests of the protocol codec (hypothesis), each against an independent model."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st
from support.crc_reference import bitwise_crc8

from sma_hil.rig import protocol

CODEC = protocol.load()
MESSAGES = [mc.name for mc in CODEC]
KNOWN_IDS = {mc.frame_id for mc in CODEC}




def signal_value(signal) -> st.SearchStrategy:
    """Any value in the DBC range of a cantools signal: integers for unscaled ones."""
    if signal.scale == 1 and signal.offset == 0:
        return st.integers(int(signal.minimum), int(signal.maximum))
    return st.floats(signal.minimum, signal.maximum, allow_nan=False)


@st.composite
def in_range_frames(draw, names=tuple(MESSAGES)):
    """A message name, payload values within the DBC ranges, and a counter."""
    name = draw(st.sampled_from(names))
    msg = CODEC.db.get_message_by_name(name)
    values = {s.name: draw(signal_value(s)) for s in msg.signals
              if s.name in CODEC[name].signals}
    return name, values, draw(st.integers(0, 15))


@settings(max_examples=300, deadline=None)
@given(in_range_frames())
def test_encode_then_decode_returns_every_value_within_its_resolution(frame):
    name, values, counter = frame
    mc = CODEC[name]
    got = CODEC.decode(mc.frame_id, mc.encode(values, counter))
    assert got.check == protocol.CHECK_OK and got.message == name
    for signal, x in values.items():
        if isinstance(x, int):
            assert got.values[signal] == x
        else:
            assert abs(got.values[signal] - x) <= mc.resolution[signal] / 2 * (1 + 1e-9)
    if mc.counter_modulus is not None:
        assert got.counter == counter == got.values["counter"]


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(MESSAGES), st.binary(min_size=8, max_size=8))
def test_decode_agrees_with_cantools_on_any_protected_payload(name, raw):
    """Our bit fields against cantools' own decoder, on every bit pattern."""
    mc = CODEC[name]
    data = bytes((bitwise_crc8(mc.data_id.to_bytes(2, "little") + raw[1:]),)) + raw[1:]
    got = mc.decode(data)
    assert got.check == protocol.CHECK_OK
    ref = CODEC.db.get_message_by_name(name).decode(data, decode_choices=False)
    assert set(ref) == set(got.values)
    for signal, x in ref.items():
        assert math.isclose(got.values[signal], x, rel_tol=1e-12, abs_tol=1e-9), signal


@settings(max_examples=100, deadline=None)
@given(in_range_frames())
def test_every_single_bit_flip_is_detected(frame):
    name, values, counter = frame
    mc = CODEC[name]
    data = mc.encode(values, counter)
    word = int.from_bytes(data, "little")
    for bit in range(8 * mc.length):
        flipped = (word ^ (1 << bit)).to_bytes(mc.length, "little")
        assert CODEC.decode(mc.frame_id, flipped).check == protocol.CHECK_BAD_CRC, bit


frame_ids = st.one_of(st.sampled_from(sorted(KNOWN_IDS)), st.integers(0, 0x7FF),
                      st.integers(-(1 << 40), 1 << 40))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(frame_ids, st.binary(max_size=12)), min_size=1, max_size=30))
def test_random_bytes_on_any_id_are_classified_and_counted(frames):
    tally = dict.fromkeys((protocol.CHECK_OK, protocol.CHECK_BAD_LENGTH,
                           protocol.CHECK_UNKNOWN_ID, protocol.CHECK_BAD_CRC), 0)
    for frame_id, data in frames:
        got = CODEC.decode(frame_id, data)
        tally[got.check] += 1
        mc = CODEC.by_id(frame_id)
        if mc is None:
            expected = protocol.CHECK_UNKNOWN_ID
        elif len(data) != mc.length:
            expected = protocol.CHECK_BAD_LENGTH
        elif bitwise_crc8(mc.data_id.to_bytes(2, "little") + data[1:]) != data[0]:
            expected = protocol.CHECK_BAD_CRC
        else:
            expected = protocol.CHECK_OK
        assert got.check == expected
        assert isinstance(got, protocol.Rejected) == (expected != protocol.CHECK_OK)
        assert got.message == (None if mc is None else mc.name)
    assert sum(tally.values()) == len(frames)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 1 << 20), st.lists(st.integers(-8, 7), max_size=60))
def test_counter_classification_matches_unbounded_sequence_numbers(start, offsets):
    """A sender's true frame numbers n (unbounded) arrive as n mod 16; each frame is offset
    by -8 .. 7 from the last accepted one. The class from the true numbers must match."""
    tracker = protocol.CounterTracker(16)
    assert tracker.classify(start % 16) == protocol.COUNTER_FIRST
    last, lost = start, 0
    for d in offsets:
        n = last + d
        if d == 1:
            expected = protocol.COUNTER_IN_ORDER
        elif d == 0:
            expected = protocol.COUNTER_REPEATED
        elif d > 1:
            expected = protocol.COUNTER_SKIPPED
            lost += d - 1
        else:
            expected = protocol.COUNTER_STALE
        assert tracker.classify(n % 16) == expected
        if expected in protocol.COUNTER_ACCEPTED:
            last = n
        assert tracker.last == last % 16
    assert tracker.lost == lost


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 1 << 40), st.integers(-(1 << 15), (1 << 15) - 1))
def test_answers_seq_staleness_matches_unbounded_sample_indices(last, d):
    """Within half the 16-bit range, stale means older in true sample indices."""
    seq = last + d
    if seq >= 0:
        assert protocol.seq_is_stale(seq % 65536, last % 65536, 16) is (seq < last)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, (1 << 29) - 1),
       st.lists(st.integers(0, (1 << 28) - 1), max_size=40),
       st.floats(100, 2000))
def test_unwrapped_rig_time_gives_the_sample_index(k0_raw, steps, rate_Hz):
    """Sample k at round(k * period_us) on a 29-bit wrapping clock unwraps to k."""
    bits = CODEC["ENCODER"].bit_length("rig_time_us")
    period_us = 1e6 / rate_Hz
    k = int(k0_raw / period_us)
    u = protocol.Unwrapper(bits)
    ks = [k]
    for s in steps:
        ks.append(ks[-1] + int(s / period_us))
    out = []
    for kk in ks:
        out.append(protocol.sample_index(u.unwrap(round(kk * period_us) % (1 << bits)),
                                         period_us))
    assert out == ks
    assert out == sorted(out)
