"""The protocol codec against the committed test vectors, cantools, and the DBC it reads."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from support.crc_reference import XOR_OUT, bitwise_crc8

from sma_hil.rig import protocol

VECTORS = json.loads((protocol.proto_dir() / "test_vectors.json").read_text())
CODEC = protocol.load()


def test_the_crc_oracle_meets_the_standards_check_value_and_residue():
    """The oracle against the CRC catalogue's CRC-8/SAE-J1850: the check value 0x4B of
    b"123456789", and a codeword (a message followed by its crc) leaving the residue 0xC4 in
    the register before the final xor."""
    assert bitwise_crc8(b"123456789") == 0x4B
    assert bitwise_crc8(b"123456789\x4b") ^ XOR_OUT == 0xC4
    assert bitwise_crc8(b"") == 0x00


def test_every_valid_vector_carries_the_oracles_e2e_crc():
    """The committed vectors answer to the oracle: over the data id, low byte first, and every
    payload byte but the crc byte."""
    for vec in VECTORS["frames"]:
        if vec["check"] != protocol.CHECK_OK:
            continue
        data = bytes.fromhex(vec["data"])
        did = VECTORS["data_ids"][vec["message"]]
        i = CODEC.db.get_message_by_name(vec["message"]).get_signal_by_name("crc").start // 8
        assert data[i] == bitwise_crc8(did.to_bytes(2, "little") + data[:i] + data[i + 1:]), \
            vec["name"]


def test_crc_matches_the_published_check_value_and_a_bitwise_implementation():
    assert protocol.crc8_sae_j1850(b"123456789") == 0x4B
    assert VECTORS["crc"]["check_crc"] == 0x4B
    for data in (b"", b"\x00", b"\xff" * 9, bytes(range(200))):
        assert protocol.crc8_sae_j1850(data) == bitwise_crc8(data)


def test_e2e_crc_covers_the_data_id_low_byte_first():
    payload = bytes.fromhex("00112233445566")
    assert protocol.e2e_crc(0x5311, payload) == bitwise_crc8(b"\x11\x53" + payload)
    assert protocol.e2e_crc(0x5311, payload) != protocol.e2e_crc(0x1153, payload)


def test_decode_logged_reads_one_message_one_direction_as_cantools_does():
    pwm, enc = CODEC["PWM_CMD"], CODEC["ENCODER"]
    sent = [pwm.encode({"duty": d, "enable": 1, "answers_seq": i}, counter=i)
            for i, d in enumerate((0.0, 0.25, 1.0))]
    reading = enc.encode({"counts": -1000, "rig_time_us": 1000, "pwm_active": 1, "fault": 0,
                          "lockstep": 0}, counter=1)
    frames = [{"id": pwm.frame_id, "dlc": 8, "data_hex": sent[0].hex(), "dir": "tx"},
              {"id": enc.frame_id, "dlc": 8, "data_hex": reading.hex(), "dir": "rx"},
              {"id": pwm.frame_id, "dlc": 8, "data_hex": sent[1].hex(), "dir": "rx"},
              {"id": pwm.frame_id, "dlc": 8, "data_hex": sent[2].hex(), "dir": "tx"}]
    got = protocol.decode_logged(frames, "PWM_CMD")
    assert got == [CODEC.db.decode_message(pwm.frame_id, d) for d in (sent[0], sent[2])]
    assert [(c["duty"], c["answers_seq"]) for c in got] == [(0.0, 0), (1.0, 2)]
    assert protocol.decode_logged(frames, "PWM_CMD", "rx", db=CODEC.db)[0]["answers_seq"] == 1
    assert protocol.decode_logged(frames, "ENCODER", "rx")[0]["counts"] == -1000
    assert protocol.decode_logged(frames, "ENCODER") == []


def test_messages_match_the_dbc():
    db = CODEC.db
    assert {m.name for m in CODEC} == {m.name for m in db.messages}
    for m in db.messages:
        mc = CODEC[m.name]
        assert CODEC.by_id(m.frame_id) is mc
        assert (mc.frame_id, mc.length) == (m.frame_id, m.length)
        assert mc.data_id == m.dbc.attributes["E2E_DataID"].value == VECTORS["data_ids"][m.name]
        assert mc.signals == tuple(s.name for s in m.signals if s.name not in ("crc", "counter"))
        assert mc.length == 8 and not m.is_extended_frame
    assert len({mc.data_id for mc in CODEC}) == len(db.messages)
    assert CODEC.by_id(0x7FF) is None


def test_safety_frames_have_the_lowest_ids():
    ids = sorted(CODEC, key=lambda mc: mc.frame_id)
    assert {ids[0].name, ids[1].name} == {"PWM_CMD", "ENCODER"}
    assert all(mc.frame_id < 0x800 for mc in CODEC)


def test_required_signal_widths_and_resolutions():
    enc, pwm = CODEC["ENCODER"], CODEC["PWM_CMD"]
    assert enc.bit_length("counts") >= 20 and enc.ranges["counts"][0] < 0
    assert enc.bit_length("rig_time_us") >= 24
    assert pwm.resolution["duty"] <= 1e-4 and pwm.ranges["duty"] == (0.0, 1.0)
    assert pwm.bit_length("answers_seq") == 16
    status = CODEC["RIG_STATUS"]
    assert status.resolution["supply_V"] <= 0.01
    a, b = CODEC["EMU_TRUTH_A"], CODEC["EMU_TRUTH_B"]
    assert a.resolution["theta_rad"] <= 1e-6 and a.ranges["theta_rad"][1] >= 8
    assert a.ranges["theta_rad"][0] <= -8
    assert a.resolution["omega_rad_s"] <= 1e-4 and a.ranges["omega_rad_s"][1] >= 50
    assert b.resolution["sigma_MPa"] <= 0.01
    assert b.ranges["sigma_MPa"][0] <= -100 and b.ranges["sigma_MPa"][1] >= 1000
    assert b.resolution["temp_C"] <= 0.01
    assert b.ranges["temp_C"][0] <= -50 and b.ranges["temp_C"][1] >= 500
    assert b.resolution["xi"] <= 1e-3 and b.ranges["xi"] == (0.0, 1.0)
    for mc in CODEC:
        assert (mc.counter_modulus is None) == mc.name.startswith("EMU_TRUTH")
    assert CODEC.db.get_message_by_name("RIG_STATUS").get_signal_by_name("state").choices == {
        0: "boot", 1: "idle", 2: "running", 3: "fault"}


@pytest.mark.parametrize("vec", VECTORS["frames"], ids=lambda v: v["name"])
def test_frame_vector(vec):
    data = bytes.fromhex(vec["data"])
    got = CODEC.decode(vec["id"], data)
    assert got.check == vec["check"]
    assert got.message == vec["message"]
    if vec["check"] != protocol.CHECK_OK:
        assert isinstance(got, protocol.Rejected)
        return
    assert isinstance(got, protocol.Decoded)
    mc = CODEC[vec["message"]]
    assert set(got.values) == set(vec["values"])
    for name, expected in vec["values"].items():
        assert type(got.values[name]) is type(expected), name
        assert math.isclose(got.values[name], expected, rel_tol=1e-12, abs_tol=1e-12), name
    assert got.counter == vec["values"].get("counter")
    assert mc.encode(vec["values"], counter=vec["values"].get("counter", 0)) == data


@pytest.mark.parametrize("seq", VECTORS["counter_sequences"], ids=lambda s: s["name"])
def test_counter_sequence_vector(seq):
    tracker = protocol.CounterTracker(seq["modulus"])
    assert [tracker.classify(c) for c in seq["counters"]] == seq["expected"]
    assert tracker.lost == seq["lost"]


def test_answers_seq_staleness_vectors():
    for case in VECTORS["answers_seq_staleness"]:
        got = protocol.seq_is_stale(case["answers_seq"], case["last_applied"], case["bits"])
        assert got is case["stale"], case


def test_every_message_has_valid_vectors_and_every_check_class_occurs():
    ok = {v["message"] for v in VECTORS["frames"] if v["check"] == protocol.CHECK_OK}
    assert ok == {mc.name for mc in CODEC}
    checks = {v["check"] for v in VECTORS["frames"]}
    assert checks == {protocol.CHECK_OK, protocol.CHECK_BAD_LENGTH, protocol.CHECK_UNKNOWN_ID,
                      protocol.CHECK_BAD_CRC}
    classes = {c for s in VECTORS["counter_sequences"] for c in s["expected"]}
    assert classes == {protocol.COUNTER_FIRST, protocol.COUNTER_IN_ORDER,
                       protocol.COUNTER_REPEATED, protocol.COUNTER_SKIPPED,
                       protocol.COUNTER_STALE}


def test_integer_signals_decode_as_int_and_scaled_ones_as_float():
    data = CODEC["ENCODER"].encode(
        {"counts": -7, "rig_time_us": 5, "pwm_active": True, "fault": 0, "lockstep": 1.0}, 3)
    values = CODEC.decode(CODEC["ENCODER"].frame_id, data).values
    assert all(type(v) is int for v in values.values())
    assert values["counts"] == -7 and values["pwm_active"] == 1 and values["lockstep"] == 1
    data = CODEC["EMU_TRUTH_B"].encode({"seq8": 1, "sigma_MPa": 1, "temp_C": 20, "xi": 1})
    values = CODEC.decode(CODEC["EMU_TRUTH_B"].frame_id, data).values
    assert type(values["seq8"]) is int
    assert all(type(values[n]) is float for n in ("sigma_MPa", "temp_C", "xi"))


def test_encode_clamps_to_the_range_and_wraps_wrapping_signals():
    pwm = CODEC["PWM_CMD"]

    def roundtrip(**values):
        return CODEC.decode(pwm.frame_id, pwm.encode(values, 17)).values

    high = roundtrip(duty=1.7, enable=3, answers_seq=65536 + 12)
    assert high["duty"] == 1.0 and high["enable"] == 1 and high["answers_seq"] == 12
    assert high["counter"] == 1
    low = roundtrip(duty=-0.5, enable=-2, answers_seq=-1)
    assert low["duty"] == 0.0 and low["enable"] == 0 and low["answers_seq"] == 65535
    enc = CODEC["ENCODER"]
    wrap = enc.bit_length("rig_time_us")
    values = {"counts": 10**9, "rig_time_us": (1 << wrap) * 3 + 77, "pwm_active": 0,
              "fault": 0, "lockstep": 0}
    got = CODEC.decode(enc.frame_id, enc.encode(values)).values
    assert got["counts"] == enc.ranges["counts"][1] and got["rig_time_us"] == 77
    assert CODEC.decode(enc.frame_id, enc.encode({**values, "counts": -10**9})).values[
        "counts"] == enc.ranges["counts"][0]


def test_encode_rejects_a_missing_signal_and_nan():
    with pytest.raises(KeyError, match="answers_seq"):
        CODEC["PWM_CMD"].encode({"duty": 0.5, "enable": 1})
    with pytest.raises(ValueError):
        CODEC["PWM_CMD"].encode({"duty": float("nan"), "enable": 1, "answers_seq": 0})


def test_decode_never_raises_on_odd_inputs():
    enc = CODEC["ENCODER"]
    good = enc.encode({"counts": 1, "rig_time_us": 2, "pwm_active": 0, "fault": 0,
                       "lockstep": 0})
    assert CODEC.decode(enc.frame_id, bytearray(good)).check == protocol.CHECK_OK
    assert CODEC.decode(enc.frame_id, memoryview(good)).check == protocol.CHECK_OK
    assert CODEC.decode(enc.frame_id, good, is_extended_id=True).check == \
        protocol.CHECK_UNKNOWN_ID
    for frame_id in (-1, 0x800, 1 << 29, 10**30):
        assert CODEC.decode(frame_id, good) == protocol.Rejected(protocol.CHECK_UNKNOWN_ID, None)
    assert CODEC.decode(enc.frame_id, good + b"\x00").check == protocol.CHECK_BAD_LENGTH
    assert CODEC.decode(enc.frame_id, b"").check == protocol.CHECK_BAD_LENGTH


def test_counter_tracker_reset_and_message_trackers():
    t = CODEC["PWM_CMD"].counter_tracker()
    assert t.modulus == 16
    assert [t.classify(c) for c in (3, 6, 6)] == ["first", "skipped", "repeated"]
    t.reset()
    assert t.classify(6) == protocol.COUNTER_FIRST and t.lost == 2
    with pytest.raises(ValueError):
        CODEC["EMU_TRUTH_A"].counter_tracker()
    assert protocol.COUNTER_ACCEPTED == {"first", "in_order", "skipped"}


def test_unwrapper_and_sample_index_recover_the_sample_across_wraps():
    bits = CODEC["ENCODER"].bit_length("rig_time_us")
    u = protocol.Unwrapper(bits)
    period_us = 1e6 / 300.0           # a non-integer period
    k0 = int((1 << bits) / period_us) - 50   # 50 samples before the first wrap
    seen = []
    for k in range(k0, k0 + 200):
        raw = round(k * period_us) % (1 << bits)
        seen.append(protocol.sample_index(u.unwrap(raw), period_us))
    assert seen == list(range(k0, k0 + 200))
    late = round((k0 + 150) * period_us) % (1 << bits)
    assert protocol.sample_index(u.unwrap(late), period_us) == k0 + 150
    assert u.latest == round((k0 + 199) * period_us)
    u.reset()
    assert u.unwrap(0) == 0


def test_load_reports_bad_files_in_one_line(tmp_path):
    with pytest.raises(protocol.ProtocolError, match="no such DBC"):
        protocol.load(tmp_path / "missing.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ this is not a dbc\n")
    with pytest.raises(protocol.ProtocolError) as err:
        protocol.load(bad)
    assert "\n" not in str(err.value)
    no_crc = tmp_path / "no_crc.dbc"
    text = (protocol.proto_dir() / "sma_rig.dbc").read_text()
    no_crc.write_text(text.replace(" SG_ crc : 0|8@1+ (1,0) [0|255] \"\" RIG\n", "", 1))
    with pytest.raises(protocol.ProtocolError, match="PWM_CMD needs .* 'crc'"):
        protocol.load(no_crc)


MOVED_ENCODER = """BO_ 300 ENCODER: 8 RIG
 SG_ counter : 0|4@1+ (1,0) [0|15] "" HOST
 SG_ pwm_active : 4|1@1+ (1,0) [0|1] "" HOST
 SG_ fault : 5|1@1+ (1,0) [0|1] "" HOST
 SG_ lockstep : 6|1@1+ (1,0) [0|1] "" HOST
 SG_ counts : 7|22@1- (1,0) [-2097152|2097151] "count" HOST
 SG_ rig_time_us : 29|27@1+ (1,0) [0|134217727] "us" HOST
 SG_ crc : 56|8@1+ (1,0) [0|255] "" HOST
"""


def test_the_codec_follows_the_dbc_not_constants(tmp_path):
    """Move ENCODER to another id, data id and layout (crc in byte 7): the codec follows."""
    text = (protocol.proto_dir() / "sma_rig.dbc").read_text()
    text = re.sub(r"BO_ 17 ENCODER:.*?\n\n", MOVED_ENCODER + "\n", text, flags=re.S)
    text = re.sub(r"\b(BO_|SG_) 17 ", r"\1 300 ", text)
    text = text.replace('BA_ "E2E_DataID" BO_ 300 21265;', 'BA_ "E2E_DataID" BO_ 300 4660;')
    path = tmp_path / "moved.dbc"
    path.write_text(text)
    codec = protocol.load(path)
    enc = codec["ENCODER"]
    assert (enc.frame_id, enc.data_id, enc.bit_length("counts")) == (300, 4660, 22)
    assert codec.by_id(17) is None
    values = {"counts": -1_500_000, "rig_time_us": 99_999_999, "pwm_active": 1, "fault": 0,
              "lockstep": 1}
    data = enc.encode(values, counter=11)
    ref = codec.db.get_message_by_name("ENCODER")
    expected = bytearray(ref.encode({**values, "counter": 11, "crc": 0}))
    expected[7] = bitwise_crc8(b"\x34\x12" + bytes(expected[:7]))
    assert data == bytes(expected)
    got = codec.decode(300, data)
    assert got.check == protocol.CHECK_OK and got.counter == 11
    assert {k: got.values[k] for k in values} == values
    assert codec.decode(17, data).check == protocol.CHECK_UNKNOWN_ID


def test_proto_dir_falls_back_to_the_installed_package(tmp_path):
    """The installed layout (sma_hil/firmware_proto inside the package) is found too."""
    site = tmp_path / "site"
    pkg = site / "sma_hil"
    shutil.copytree(Path(protocol.__file__).parents[1], pkg,
                    ignore=shutil.ignore_patterns("__pycache__", "firmware_proto"))
    shutil.copytree(protocol.proto_dir(), pkg / "firmware_proto")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    code = ("from sma_hil.rig import protocol; c = protocol.load(); "
            "print(protocol.proto_dir()); print(len(list(c)))")
    env = dict(os.environ, PYTHONPATH=str(site))
    out = subprocess.run([sys.executable, "-c", code], cwd=elsewhere, env=env,
                         capture_output=True, text=True, check=True).stdout.split()
    assert Path(out[0]) == (pkg / "firmware_proto").resolve()
    assert int(out[1]) == len(CODEC.db.messages)


def test_value_tables_name_and_number_both_ways():
    codec = protocol.load()
    tables = 0
    for message in codec.db.messages:
        mc = codec[message.name]
        for signal in message.signals:
            for value, name in (signal.choices or {}).items():
                tables += 1
                assert mc.choice(signal.name, str(name)) == int(value)
                assert mc.label(signal.name, int(value)) == str(name)
    assert tables >= 10
    with pytest.raises(KeyError):
        codec["RIG_CONTROL"].choice("command", "explode")
    assert codec["RIG_STATUS"].label("state", 99) == "99"


def test_counter_ranges_come_from_the_dbc():
    """What each sender's counter wraps at is 2**(its counter signal's bits) in the DBC; the
    truth frames have no counter."""
    import cantools

    db = cantools.database.load_file(str(protocol.proto_dir() / protocol.DBC_NAME))
    for m in db.messages:
        sig = next((s for s in m.signals if s.name == protocol.COUNTER_SIGNAL), None)
        if sig is None:
            with pytest.raises(ValueError):
                CODEC[m.name].counter_range()
        else:
            assert CODEC[m.name].counter_range() == 2 ** sig.length
            assert CODEC[m.name].counter_tracker().modulus == 2 ** sig.length
