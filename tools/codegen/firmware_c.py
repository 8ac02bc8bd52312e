"""Regenerate the firmware side of the rig protocol from firmware_proto/sma_rig.dbc.

Writes, in firmware_proto/ (every file but the ones named hand-written in PROTOCOL.md):

    sma_rig.h, sma_rig.c   pack/unpack, by `cantools generate_c_source --use-round`
                           (the run date is left out of the banner, so regeneration is stable)
    sma_rig_e2e_table.c    each message's E2E layout (data id, crc byte, counter bits), read by
                           the hand-written sma_rig_e2e.c
    test_vectors.json      the protocol's test vectors: the cases listed below, packed by
                           cantools' own encoder and protected by the protocol's CRC
                           (the tests check every vector's CRC against their bit-by-bit
                           oracle, written from the standard independently of the codec)
    test_vectors.h         the vectors as C data with per-message pack/unpack glue over the
                           generated code, for the hand-written check_vectors.c
    PROTOCOL.md            only the message tables between the "generated" markers

    python tools/codegen/firmware_c.py           regenerate
    python tools/codegen/firmware_c.py --check   compare with the committed files; exit 1 naming
                                             each file that differs
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import cantools
from cantools.database.can.c_source import camel_to_snake_case as snake

from sma_hil.rig.protocol import CRC8_INIT as INIT
from sma_hil.rig.protocol import CRC8_POLY as POLY
from sma_hil.rig.protocol import CRC8_XOR_OUT as XOR_OUT
from sma_hil.rig.protocol import crc8_sae_j1850 as crc8

ROOT = Path(__file__).resolve().parents[2]

PROTO = ROOT / "firmware_proto"
DB_NAME = "sma_rig"
BEGIN = "<!-- generated message tables: tools/codegen/firmware_c.py, do not edit by hand -->"
END = "<!-- end of generated message tables -->"
CHECKS = ("ok", "bad_length", "unknown_id", "bad_crc")
CLASSES = ("first", "in_order", "repeated", "skipped", "stale")

# Valid frames: (case name, message, counter, physical values of the payload signals).
#: (case, message, counter, the signals' physical values) of each valid frame
VALID: list[tuple[str, str, int, dict[str, float]]] = [
    ("PWM_CMD all zero", "PWM_CMD", 0, {"enable": 0, "duty": 0.0, "answers_seq": 0}),
    ("PWM_CMD quarter duty", "PWM_CMD", 1, {"enable": 1, "duty": 0.25, "answers_seq": 1234}),
    ("PWM_CMD full duty, last seq", "PWM_CMD", 15,
     {"enable": 1, "duty": 1.0, "answers_seq": 65535}),
    ("ENCODER all zero", "ENCODER", 0,
     {"pwm_active": 0, "fault": 0, "lockstep": 0, "counts": 0, "rig_time_us": 0}),
    ("ENCODER rest angle -pi/4 at 8000 counts/rev", "ENCODER", 1,
     {"pwm_active": 1, "fault": 0, "lockstep": 0, "counts": -1000, "rig_time_us": 1000}),
    ("ENCODER largest values", "ENCODER", 15,
     {"pwm_active": 1, "fault": 1, "lockstep": 1, "counts": 524287,
      "rig_time_us": 536870911}),
    ("ENCODER most negative counts", "ENCODER", 8,
     {"pwm_active": 0, "fault": 1, "lockstep": 1, "counts": -524288, "rig_time_us": 123456789}),
    ("RIG_CONTROL none", "RIG_CONTROL", 0, {"command": 0, "mode": 0}),
    ("RIG_CONTROL start lockstep", "RIG_CONTROL", 1, {"command": 1, "mode": 1}),
    ("RIG_CONTROL stop", "RIG_CONTROL", 2, {"command": 2, "mode": 0}),
    ("RIG_CONTROL clear_faults", "RIG_CONTROL", 9, {"command": 3, "mode": 1}),
    ("RIG_STATUS boot", "RIG_STATUS", 0,
     {"state": 0, "fault_watchdog": 0, "fault_overcurrent": 0, "fault_supply_low": 0,
      "control_counter": 0, "supply_V": 12.0, "sample_period_us": 1000, "rejected_frames": 0}),
    ("RIG_STATUS running", "RIG_STATUS", 5,
     {"state": 2, "fault_watchdog": 0, "fault_overcurrent": 0, "fault_supply_low": 0,
      "control_counter": 1, "supply_V": 11.87, "sample_period_us": 5000,
      "rejected_frames": 3}),
    ("RIG_STATUS every fault", "RIG_STATUS", 14,
     {"state": 3, "fault_watchdog": 1, "fault_overcurrent": 1, "fault_supply_low": 1,
      "control_counter": 15, "supply_V": 40.95, "sample_period_us": 16383,
      "rejected_frames": 16383}),
    ("EMU_TRUTH_A initial state", "EMU_TRUTH_A", 0,
     {"seq8": 0, "theta_rad": -0.785398, "omega_rad_s": 0.0}),
    ("EMU_TRUTH_A largest values", "EMU_TRUTH_A", 0,
     {"seq8": 255, "theta_rad": 8.388607, "omega_rad_s": -83.88608}),
    ("EMU_TRUTH_B initial state", "EMU_TRUTH_B", 0,
     {"seq8": 0, "sigma_MPa": 98.1, "temp_C": 20.0, "xi": 1.0}),
    ("EMU_TRUTH_B range ends", "EMU_TRUTH_B", 0,
     {"seq8": 200, "sigma_MPa": -1310.72, "temp_C": 605.35, "xi": 0.0}),
]

# Counter sequences on one stream (4-bit counters), with the classifications the protocol
# requires and the frames lost in skips, written out by hand from PROTOCOL.md.
COUNTER_SEQUENCES = [
    ("in order across the wrap", [14, 15, 0, 1, 2],
     ["first", "in_order", "in_order", "in_order", "in_order"], 0),
    ("repeats are rejected and keep the reference", [3, 3, 4, 4, 5],
     ["first", "repeated", "in_order", "repeated", "in_order"], 0),
    ("skip across the wrap", [14, 1, 2], ["first", "skipped", "in_order"], 2),
    ("largest skip", [0, 7, 8], ["first", "skipped", "in_order"], 6),
    ("delta 8 is stale", [0, 8, 1], ["first", "stale", "in_order"], 0),
    ("one back is stale", [5, 4, 6], ["first", "stale", "in_order"], 0),
    ("stale across the wrap", [1, 15, 9, 2], ["first", "stale", "stale", "in_order"], 0),
    ("restarted sender ahead of the reference", [10, 0, 1], ["first", "skipped", "in_order"], 5),
    ("restarted sender behind the reference", [3, 0, 1, 2, 3, 4],
     ["first", "stale", "stale", "stale", "repeated", "in_order"], 0),
    ("every counter in order twice round", [*range(16), *range(16)],
     ["first", *["in_order"] * 31], 0),
]

# PWM_CMD.answers_seq staleness (16 bits): (last applied or None, answers_seq, stale).
STALENESS = [
    (None, 5, False),
    (100, 101, False),
    (100, 100, False),
    (100, 99, True),
    (100, 150, False),
    (65535, 0, False),
    (0, 65535, True),
    (0, 32767, False),
    (0, 32768, True),
    (40000, 7233, True),
    (40000, 7231, False),
]


def data_id(message) -> int:
    return int(message.dbc.attributes["E2E_DataID"].value)


def crc_byte(message) -> int:
    return message.get_signal_by_name("crc").start // 8


def protect(message, payload: bytes) -> bytes:
    """Put the E2E profile 1 crc into ``payload`` of ``message``."""
    i, did = crc_byte(message), data_id(message)
    crc = crc8(bytes((did & 0xFF, did >> 8)) + payload[:i] + payload[i + 1:])
    return payload[:i] + bytes((crc,)) + payload[i + 1:]


def frame(name: str, frame_id: int, data: bytes, check: str, message: str | None,
          values: dict | None = None) -> dict:
    out = {"name": name, "id": frame_id, "data": data.hex(), "check": check, "message": message}
    if values is not None:
        out["values"] = values
    return out


def vectors(db) -> dict:
    """Every test vector, built from the cases above with cantools' encoder."""
    frames = []
    packed = {}
    for name, msg_name, counter, phys in VALID:
        m = db.get_message_by_name(msg_name)
        raw = dict(phys, crc=0)
        if any(s.name == "counter" for s in m.signals):
            raw["counter"] = counter
        data = protect(m, m.encode(raw, scaling=True, strict=True))
        decoded = m.decode(data, decode_choices=False, scaling=True)
        frames.append(frame(name, m.frame_id, data, "ok", msg_name,
                            {s.name: decoded[s.name] for s in m.signals}))
        packed[name] = (m, data)
    enc_m, enc = packed["ENCODER rest angle -pi/4 at 8000 counts/rev"]
    pwm_m, pwm = packed["PWM_CMD quarter duty"]
    status_m, status = packed["RIG_STATUS running"]
    i = crc_byte(enc_m)
    frames += [
        frame("ENCODER crc off by one bit", enc_m.frame_id,
              enc[:i] + bytes((enc[i] ^ 0x01,)) + enc[i + 1:], "bad_crc", "ENCODER"),
        frame("PWM_CMD one payload bit flipped", pwm_m.frame_id,
              pwm[:2] + bytes((pwm[2] ^ 0x01,)) + pwm[3:], "bad_crc", "PWM_CMD"),
        frame("RIG_STATUS last payload bit flipped", status_m.frame_id,
              status[:7] + bytes((status[7] ^ 0x80,)) + status[8:], "bad_crc", "RIG_STATUS"),
        frame("ENCODER payload on the PWM_CMD id (other data id)", pwm_m.frame_id, enc,
              "bad_crc", "PWM_CMD"),
        frame("PWM_CMD all-zero payload", pwm_m.frame_id, bytes(8), "bad_crc", "PWM_CMD"),
        frame("ENCODER all-ones payload", enc_m.frame_id, bytes([0xFF] * 8), "bad_crc",
              "ENCODER"),
        frame("PWM_CMD truncated to 7 bytes", pwm_m.frame_id, pwm[:7], "bad_length", "PWM_CMD"),
        frame("ENCODER with no payload", enc_m.frame_id, b"", "bad_length", "ENCODER"),
        frame("RIG_STATUS with 4 bytes", status_m.frame_id, status[:4], "bad_length",
              "RIG_STATUS"),
        frame("valid ENCODER payload on id 0x000", 0x000, enc, "unknown_id", None),
        frame("valid ENCODER payload on id 0x012", 0x012, enc, "unknown_id", None),
        frame("valid PWM_CMD payload on id 0x7FF", 0x7FF, pwm, "unknown_id", None),
        frame("short frame on an unknown id", 0x123, pwm[:3], "unknown_id", None),
    ]
    bits = db.get_message_by_name("PWM_CMD").get_signal_by_name("answers_seq").length
    return {
        "about": "Test vectors of firmware_proto/sma_rig.dbc (see PROTOCOL.md). Generated by "
                 "tools/codegen/firmware_c.py: payloads packed by cantools, crc by a bitwise "
                 "CRC-8 SAE J1850. 'data' is the payload in hex, byte 0 first; 'values' are "
                 "the physical values of every signal of a valid frame.",
        "crc": {"algorithm": "CRC-8 SAE J1850, AUTOSAR E2E profile 1", "poly": f"0x{POLY:02X}",
                "init": f"0x{INIT:02X}", "xor_out": f"0x{XOR_OUT:02X}",
                "check_data": b"123456789".hex(), "check_crc": crc8(b"123456789")},
        "data_ids": {m.name: data_id(m) for m in db.messages},
        "frames": frames,
        "counter_sequences": [
            {"name": n, "modulus": 16, "counters": c, "expected": e, "lost": lost}
            for n, c, e, lost in COUNTER_SEQUENCES],
        "answers_seq_staleness": [
            {"bits": bits, "last_applied": last, "answers_seq": seq, "stale": stale}
            for last, seq, stale in STALENESS],
    }


def cantools_c(dbc: Path) -> dict[str, str]:
    """sma_rig.h and sma_rig.c from `cantools generate_c_source`, banner date removed."""
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-m", "cantools", "generate_c_source", "--use-round",
                        "--database-name", DB_NAME, "-o", tmp, str(dbc)],
                       check=True, capture_output=True)
        out = {}
        for name in (f"{DB_NAME}.h", f"{DB_NAME}.c"):
            text = (Path(tmp) / name).read_text()
            out[name] = re.sub(r"(generated by cantools version \S+) .*?\d{4}\.$", r"\1.",
                               text, flags=re.M)
    return out


def e2e_table_c(db) -> str:
    rows = []
    for m in db.messages:
        counter = next((s for s in m.signals if s.name == "counter"), None)
        start, bits = (counter.start, counter.length) if counter else (-1, 0)
        rows.append(f"    {{0x{m.frame_id:03X}u, {m.length}u, 0x{data_id(m):04X}u, "
                    f"{crc_byte(m)}u, {start}, {bits}u}},  /* {m.name} */")
    return ("/* Generated from sma_rig.dbc by tools/codegen/firmware_c.py: do not edit. */\n\n"
            '#include "sma_rig_e2e.h"\n\n'
            "const struct sma_rig_e2e_message sma_rig_e2e_messages[] = {\n"
            + "\n".join(rows) + "\n};\n\n"
            "const size_t sma_rig_e2e_message_count =\n"
            "    sizeof(sma_rig_e2e_messages) / sizeof(sma_rig_e2e_messages[0]);\n")


def c_double(x: float | int) -> str:
    return repr(float(x))


def vectors_h(db, vec: dict) -> str:
    """The vectors as C data, and pack/unpack glue over the generated code per message."""
    out = ["/* Generated from test_vectors.json and sma_rig.dbc by tools/codegen/firmware_c.py:",
           " * do not edit. Included once, by check_vectors.c. */", "",
           "#include <stdbool.h>", "#include <stddef.h>", "#include <stdint.h>", "",
           '#include "sma_rig.h"', '#include "sma_rig_e2e.h"', ""]
    nmax = max(len(m.signals) for m in db.messages)
    out.append(f"#define VEC_MAX_SIGNALS ({nmax})")
    out.append("")
    for m in db.messages:
        p = f"{DB_NAME}_{snake(m.name)}"
        out.append(f"static int vec_unpack_{snake(m.name)}(const uint8_t *data, size_t size, "
                   "double *values)")
        out.append("{")
        out.append(f"    struct {p}_t msg;")
        out.append("")
        out.append(f"    if ({p}_unpack(&msg, data, size) != 0) {{")
        out.append("        return -1;")
        out.append("    }")
        for i, s in enumerate(m.signals):
            out.append(f"    values[{i}] = {p}_{snake(s.name)}_decode(msg.{snake(s.name)});")
        out.append("    return 0;")
        out.append("}")
        out.append("")
        out.append(f"static int vec_pack_{snake(m.name)}(const double *values, uint8_t *data, "
                   "size_t size)")
        out.append("{")
        out.append(f"    struct {p}_t msg;")
        out.append("")
        out.append(f"    {p}_init(&msg);")
        for i, s in enumerate(m.signals):
            out.append(f"    msg.{snake(s.name)} = {p}_{snake(s.name)}_encode(values[{i}]);")
        out.append(f"    return {p}_pack(data, &msg, size);")
        out.append("}")
        out.append("")
    out.append("struct vec_message {")
    out.append("    const char *name;")
    out.append("    size_t signal_count;")
    out.append("    const char *signals[VEC_MAX_SIGNALS];")
    out.append("    int (*unpack)(const uint8_t *data, size_t size, double *values);")
    out.append("    int (*pack)(const double *values, uint8_t *data, size_t size);")
    out.append("};")
    out.append("")
    out.append("static const struct vec_message vec_messages[] = {")
    index = {}
    for k, m in enumerate(db.messages):
        index[m.name] = k
        names = ", ".join(f'"{s.name}"' for s in m.signals)
        out.append(f'    {{"{m.name}", {len(m.signals)}u, {{{names}}}, '
                   f"vec_unpack_{snake(m.name)}, vec_pack_{snake(m.name)}}},")
    out.append("};")
    out.append("")
    out.append("struct vec_frame {")
    out.append("    const char *name;")
    out.append("    uint32_t frame_id;")
    out.append("    size_t size;")
    out.append("    uint8_t data[8];")
    out.append("    enum sma_rig_check check;")
    out.append("    int message;  /* index into vec_messages for valid frames, else -1 */")
    out.append("    double values[VEC_MAX_SIGNALS];")
    out.append("};")
    out.append("")
    out.append("static const struct vec_frame vec_frames[] = {")
    for f in vec["frames"]:
        data = bytes.fromhex(f["data"])
        bytes_c = ", ".join(f"0x{b:02X}" for b in data) or "0"
        check = f"SMA_RIG_CHECK_{f['check'].upper()}"
        if f["check"] == "ok":
            m = db.get_message_by_name(f["message"])
            vals = ", ".join(c_double(f["values"][s.name]) for s in m.signals)
            msg = index[f["message"]]
        else:
            vals, msg = "0.0", -1
        out.append(f'    {{"{f["name"]}", 0x{f["id"]:03X}u, {len(data)}u, {{{bytes_c}}}, '
                   f"{check}, {msg}, {{{vals}}}}},")
    out.append("};")
    out.append("")
    out.append("struct vec_counters {")
    out.append("    const char *name;")
    out.append("    uint8_t bits;")
    out.append("    size_t count;")
    out.append("    uint8_t counters[40];")
    out.append("    enum sma_rig_counter_class expected[40];")
    out.append("    uint32_t lost;")
    out.append("};")
    out.append("")
    out.append("static const struct vec_counters vec_counter_sequences[] = {")
    for s in vec["counter_sequences"]:
        bits = s["modulus"].bit_length() - 1
        cs = ", ".join(str(c) for c in s["counters"])
        es = ", ".join(f"SMA_RIG_COUNTER_{e.upper()}" for e in s["expected"])
        out.append(f'    {{"{s["name"]}", {bits}u, {len(s["counters"])}u, {{{cs}}},')
        out.append(f"     {{{es}}}, {s['lost']}u}},")
    out.append("};")
    out.append("")
    out.append("struct vec_staleness {")
    out.append("    unsigned bits;")
    out.append("    bool has_last;")
    out.append("    uint32_t last_applied;")
    out.append("    uint32_t answers_seq;")
    out.append("    bool stale;")
    out.append("};")
    out.append("")
    out.append("static const struct vec_staleness vec_staleness[] = {")
    for s in vec["answers_seq_staleness"]:
        last = s["last_applied"]
        out.append(f"    {{{s['bits']}u, {'false' if last is None else 'true'}, "
                   f"{0 if last is None else last}u, {s['answers_seq']}u, "
                   f"{'true' if s['stale'] else 'false'}}},")
    out.append("};")
    out.append("")
    out.append(f"static const uint8_t vec_crc_check_data[] = {{"
               f"{', '.join(f'0x{b:02X}' for b in bytes.fromhex(vec['crc']['check_data']))}}};")
    out.append(f"static const uint8_t vec_crc_check_value = 0x{vec['crc']['check_crc']:02X}u;")
    return "\n".join(out) + "\n"


def _fmt(x: float) -> str:
    return f"{x:.4g}" if 0 < abs(x) < 1e-4 else f"{x:.10g}"


def _rate(m) -> str:
    if m.cycle_time is None:
        return "on demand"
    if m.cycle_time == 1:
        return "every sample (1 ms at the default 1 kHz)"
    return f"every {m.cycle_time} ms ({1000 // m.cycle_time} Hz)"


def message_tables(db) -> str:
    """The markdown tables of every message and signal, as PROTOCOL.md shows them."""
    out = [BEGIN, ""]
    for m in db.messages:
        receivers = sorted({r for s in m.signals for r in s.receivers})
        out.append(f"### {m.name}: id 0x{m.frame_id:03X}, {', '.join(m.senders)} → "
                   f"{', '.join(receivers)}, {_rate(m)}, data id 0x{data_id(m):04X}")
        out.append("")
        out.append(m.comment or "")
        out.append("")
        out.append("| signal | bits | type | unit | range | resolution | meaning |")
        out.append("|---|---|---|---|---|---|---|")
        for s in m.signals:
            kind = ("int" if s.is_signed else "uint") + str(s.length)
            if s.scale != 1 or s.offset != 0:
                kind += f" × {_fmt(s.scale)}" + (f" {s.offset:+g}" if s.offset else "")
            wraps = s.dbc is not None and "Wraps" in s.dbc.attributes
            lo, hi = _fmt(s.minimum), _fmt(s.maximum)
            rng = f"{lo} .. {hi}" + (f" (wraps at 2^{s.length})" if wraps else "")
            meaning = s.comment or ""
            if s.choices:
                meaning += " Values: " + ", ".join(f"{k} {v}" for k, v in s.choices.items())
            bits = f"{s.start}" if s.length == 1 else f"{s.start}..{s.start + s.length - 1}"
            out.append(f"| `{s.name}` | {bits} | {kind} | {s.unit or ''} | {rng} | "
                       f"{_fmt(s.scale)} | {meaning.strip()} |")
        out.append("")
    out.append(END)
    return "\n".join(out)


def protocol_md(db, current: str) -> str:
    """``current`` PROTOCOL.md text with its generated section replaced."""
    start, end = current.find(BEGIN), current.find(END)
    if start < 0 or end < start:
        raise SystemExit(f"codegen/firmware_c.py: PROTOCOL.md lacks the markers {BEGIN!r} .. "
                         f"{END!r}")
    return current[:start] + message_tables(db) + current[end + len(END):]


def generate(proto: Path) -> dict[str, str]:
    """Every generated file's name and text, from ``proto``/sma_rig.dbc."""
    dbc = proto / f"{DB_NAME}.dbc"
    db = cantools.database.load_file(str(dbc), database_format="dbc")
    vec = vectors(db)
    files = cantools_c(dbc)
    files["sma_rig_e2e_table.c"] = e2e_table_c(db)
    files["test_vectors.json"] = json.dumps(vec, indent=1) + "\n"
    files["test_vectors.h"] = vectors_h(db, vec)
    files["PROTOCOL.md"] = protocol_md(db, (proto / "PROTOCOL.md").read_text())
    return files


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true",
                    help="compare with the committed files instead of writing them")
    ap.add_argument("--proto-dir", type=Path, default=PROTO,
                    help="the firmware_proto directory (default: the checkout's)")
    args = ap.parse_args()
    proto = args.proto_dir
    files = generate(proto)
    if args.check:
        stale = [n for n, text in files.items()
                 if not (proto / n).is_file() or (proto / n).read_text() != text]
        if stale:
            print(f"codegen/firmware_c.py: out of date: {', '.join(stale)} "
                  "(run python tools/codegen/firmware_c.py and commit)", file=sys.stderr)
            raise SystemExit(1)
        print(f"codegen/firmware_c.py: {len(files)} generated files up to date")
        return
    for name, text in files.items():
        (proto / name).write_text(text)
    print(f"codegen/firmware_c.py: wrote {', '.join(files)} in {proto}")


if __name__ == "__main__":
    main()
