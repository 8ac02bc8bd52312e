"""The emulated firmware alone, on no bus and no clock: fed frames at explicit times, it keeps
PROTOCOL.md's rules (its watchdog, the supply-low hysteresis, the counter classes and stale
commands), whatever schedule later drives it."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
from support.rig_client import accepted

from sma_hil import config
from sma_hil.plant import model
from sma_hil.rig import protocol
from sma_hil.rig.faults import FrameFaults, parse
from sma_hil.rig.firmware import SUPPLY_LOW_V, SUPPLY_OK_V, Firmware

CFG = config.Config()
CODEC = protocol.load()
CMD, CTL = CODEC["PWM_CMD"], CODEC["RIG_CONTROL"]
COUNTERS = CMD.counter_range()
SEQ_MODULUS = 1 << CMD.bit_length("answers_seq")
PROTOCOL_MD = (protocol.proto_dir() / "PROTOCOL.md").read_text()


class Rig:
    """A Firmware whose frames are collected (decoded) and whose host is this object."""

    def __init__(self, cfg: config.Config = CFG, faults: str = "") -> None:
        self.sent: list[protocol.Decoded | protocol.Rejected] = []
        self.events: list[str] = []
        self.fw = Firmware(cfg, CODEC, FrameFaults(parse(faults)),
                           lambda frame_id, data: self.sent.append(CODEC.decode(frame_id, data)),
                           on_event=lambda level, kind, text: self.events.append(kind))
        self.cmd_counter = 0
        self.ctl_counter = 0

    def control(self, command: str, now_s: float, mode: str = "real_time") -> None:
        self.ctl_counter = (self.ctl_counter + 1) % CTL.counter_range()
        self.fw.receive(CTL.frame_id, CTL.encode({"command": CTL.choice("command", command),
                                                  "mode": CTL.choice("mode", mode)},
                                                 counter=self.ctl_counter), now_s)

    def command_frame(self, answers: int, volts: float, enable: bool = True,
                      counter: int | None = None) -> bytes:
        """A PWM_CMD for ``volts``; the next counter unless ``counter`` is given."""
        if counter is None:
            self.cmd_counter = counter = (self.cmd_counter + 1) % COUNTERS
        return CMD.encode({"duty": model.volts_to_duty(self.fw.p, volts), "enable": int(enable),
                           "answers_seq": answers % SEQ_MODULUS}, counter=counter)

    def command(self, answers: int, volts: float, now_s: float, **kwargs) -> None:
        self.fw.receive(CMD.frame_id, self.command_frame(answers, volts, **kwargs), now_s)

    def status(self) -> dict:
        self.fw.send_status()
        return accepted(self.sent[-1]).values

    def encoder(self) -> dict:
        """Sample k (the newest ENCODER frame it sent)."""
        self.fw.sample()
        return accepted([d for d in self.sent if d.message == "ENCODER"][-1]).values


def state(name: str) -> int:
    return CODEC["RIG_STATUS"].choice("state", name)


def decoded_duty(rig: Rig, volts: float) -> float:
    """The duty the firmware decodes from a PWM_CMD for ``volts``."""
    return accepted(CMD.decode(rig.command_frame(0, volts, counter=0))).values["duty"]


def test_the_watchdog_drives_zero_volts_after_its_time_without_a_valid_command():
    """PROTOCOL.md: armed in RUNNING, restarted by each valid PWM_CMD; no valid one for the
    watchdog time: 0 V, fault_watchdog, FAULT. Frames failing the checks do not feed it; the
    next valid command clears the flag and is applied."""
    rig = Rig()
    fw, w = rig.fw, CFG.emulator.watchdog_s
    rig.control("start", 0.0)
    fw.check_watchdog(10 * w)                             # IDLE: not armed
    assert fw.state == state("idle") and not fw.fault_watchdog
    rig.command(0, 9.0, now_s=1.0)
    assert fw.state == state("running") and fw.volts > 0
    repeated = rig.command_frame(0, 9.0, counter=rig.cmd_counter)
    bad = bytearray(rig.command_frame(0, 9.0, counter=(rig.cmd_counter + 1) % COUNTERS))
    bad[3] ^= 0x01                                        # the crc no longer matches
    fw.receive(CMD.frame_id, bytes(bad), 1.0 + 0.5 * w)
    fw.receive(CMD.frame_id, repeated, 1.0 + 0.6 * w)
    assert fw.stats.rejected == {"bad_crc": 1, "command_repeated": 1}
    fw.check_watchdog(1.0 + 0.99 * w)
    assert fw.state == state("running") and fw.volts > 0
    fw.check_watchdog(1.0 + 1.01 * w)                     # counted from the last valid one
    assert fw.fault_watchdog and fw.state == state("fault") and fw.volts == 0.0
    assert fw.stats.watchdog_trips == 1 and rig.events.count("rig_watchdog") == 1
    status = rig.status()
    assert status["fault_watchdog"] == 1 and status["state"] == state("fault")
    frame = rig.encoder()
    assert frame["fault"] == 1 and frame["pwm_active"] == 0
    rig.command(1, 6.0, now_s=2.0)
    assert not fw.fault_watchdog and fw.state == state("running") and fw.volts > 0
    fw.check_watchdog(2.0 + 0.99 * w)
    assert fw.state == state("running")
    rig.command(2, 6.0, now_s=2.1, enable=False)
    assert fw.state == state("idle") and fw.volts == 0.0


def test_in_lockstep_the_watchdog_guards_liveness_only():
    """PROTOCOL.md: in lockstep the watchdog takes the longer of its time and 1 s."""
    rig = Rig()
    rig.control("start", 0.0, mode="lockstep")
    assert rig.fw.lockstep
    assert rig.fw.watchdog_s == max(CFG.emulator.watchdog_s, protocol.LOCKSTEP_TIMEOUT_S)
    rig.command(0, 9.0, now_s=0.0)
    rig.fw.check_watchdog(0.5 * protocol.LOCKSTEP_TIMEOUT_S)
    assert rig.fw.state == state("running")


def test_the_supply_thresholds_are_protocol_md_s():
    below = re.search(r"measured below ([\d.]+) V", PROTOCOL_MD)
    above = re.search(r"back above ([\d.]+) V", PROTOCOL_MD)
    assert below and above
    assert (SUPPLY_LOW_V, SUPPLY_OK_V) == (float(below.group(1)), float(above.group(1)))


LOW, BETWEEN, OK = SUPPLY_LOW_V - 0.1, (SUPPLY_LOW_V + SUPPLY_OK_V) / 2, SUPPLY_OK_V + 0.1


@pytest.mark.parametrize("nominal_V,sag_V,during,after", [
    (12.0, BETWEEN, False, False),       # set only below SUPPLY_LOW_V
    (12.0, LOW, True, False),
    (BETWEEN, LOW, True, True),          # cleared only above SUPPLY_OK_V: the fault holds
    (OK, LOW, True, False),
    (BETWEEN, BETWEEN, False, False),
])
def test_the_supply_low_fault_has_its_hysteresis(nominal_V, sag_V, during, after):
    """PROTOCOL.md: below 9.0 V the supply-low fault drives 0 V (FAULT, in the ENCODER frame
    of the first sample below); it clears only when the supply is back above 9.5 V."""
    cfg = CFG.replace(pwm={"V_supply_V": nominal_V}, safety={"V_max_V": min(nominal_V, 9.0)})
    rig = Rig(cfg, faults=f"sag_at_s=0.1,sag_for_s=0.1,sag_V={sag_V}")
    fw = rig.fw
    rig.control("start", 0.0)
    flags = []
    for k in range(300):
        rig.command(k, 8.0, now_s=k * fw.dt_s)
        frame = rig.encoder()
        assert frame["fault"] == int(fw.fault_supply_low)
        assert (fw.volts == 0.0) == fw.fault_supply_low
        flags.append(fw.fault_supply_low)
        fw.advance()
    sag = [k for k in range(300) if fw.faults.sagging(k * fw.dt_s)]
    assert sag == list(range(sag[0], sag[-1] + 1)) and 0 < sag[0] and sag[-1] < 299
    assert not any(flags[:sag[0]])
    assert set(flags[sag[0]:sag[-1] + 1]) == {during}
    assert set(flags[sag[-1] + 1:]) == {after}
    assert rig.events.count("rig_supply_low") == int(during)
    assert rig.events.count("rig_supply_ok") == int(during and not after)
    assert rig.status()["fault_supply_low"] == int(after)


@pytest.mark.parametrize("delta", range(COUNTERS))
def test_a_command_counter_is_classified_as_the_protocol_table_says(delta):
    """PROTOCOL.md: delta = (counter - last accepted) mod 16: 1 in order, 2 .. 7 skipped (both
    applied), 0 repeated and 8 .. 15 stale (rejected, counted in RIG_STATUS rejected_frames,
    never applied); a rejected frame leaves the reference where it was."""
    rig = Rig()
    fw = rig.fw
    rig.control("start", 0.0)
    first = 5
    rig.command(0, 6.0, now_s=0.0, counter=first)                 # the first: accepted
    rig.command(1, 9.0, now_s=0.001, counter=(first + delta) % COUNTERS)
    accepted = 1 <= delta < COUNTERS // 2
    assert (fw.duty == decoded_duty(rig, 9.0)) == accepted
    assert fw.stats.commands_applied == 1 + accepted
    want = {} if accepted else {"command_repeated" if delta == 0 else "command_stale": 1}
    assert fw.stats.rejected == want
    assert rig.status()["rejected_frames"] == (0 if accepted else 1)
    if not accepted:                                  # the reference stayed at ``first``
        rig.command(1, 9.0, now_s=0.002, counter=(first + 1) % COUNTERS)
        assert fw.stats.commands_applied == 2


@pytest.mark.parametrize("back,stale", [(0, False), (1, True), (SEQ_MODULUS // 2, True),
                                        (SEQ_MODULUS // 2 - 1, True),
                                        (SEQ_MODULUS // 2 + 1, False)])
def test_a_command_answering_an_older_sample_is_rejected(back, stale):
    """PROTOCOL.md check 5: with d = (answers_seq - last applied) mod 65536, d >= 32768 is
    older (rejected, the counter reference kept); d = 0, the same sample again, is not."""
    rig = Rig()
    fw = rig.fw
    rig.control("start", 0.0)
    last = 40000
    rig.command(last, 6.0, now_s=0.0)
    rig.command(last - back, 9.0, now_s=0.001)
    assert fw.stats.rejected == ({"command_stale_seq": 1} if stale else {})
    assert fw.last_answered == (last if stale else (last - back) % SEQ_MODULUS)
    assert fw.stats.commands_applied == 1 + (not stale)
    assert fw.duty == decoded_duty(rig, 6.0 if stale else 9.0)
    if stale:                                # the rejected frame's counter is the next one
        rig.command(last + 1, 9.0, now_s=0.002, counter=rig.cmd_counter)
        assert fw.stats.commands_applied == 2 and fw.last_answered == last + 1


def test_a_control_frame_with_a_stale_counter_is_not_acted_on():
    rig = Rig()
    rig.control("start", 0.0)
    rig.ctl_counter -= 2                              # the next is 1 behind: delta 15, stale
    rig.control("stop", 0.1)
    assert rig.fw.streaming and rig.fw.stats.rejected == {"control_counter": 1}


def test_a_start_restarts_the_stream_from_the_initial_plant():
    rig = Rig()
    fw = rig.fw
    rig.control("start", 0.0)
    rig.command(0, 9.0, now_s=0.0)
    for _ in range(50):
        fw.sample()
        fw.advance()
    initial = tuple(model.initial_state(fw.p)[:5])    # theta, omega, sigma, temp, xi
    assert fw.k == 50 and tuple(fw.truth) != initial
    rig.control("start", 1.0)
    assert fw.k == 0 and tuple(fw.truth) == initial
    assert fw.duty == 0.0 and not fw.enable and fw.last_answered is None
    assert rig.encoder()["rig_time_us"] == 0
    rig.command(0, 9.0, now_s=1.0, counter=0)     # the command counter's reference was reset
    assert fw.stats.commands_applied == 2


def test_the_emulated_rig_takes_its_moduli_and_verdicts_from_the_protocol():
    """Counter ranges, sequence moduli and check or counter verdicts come from
    sma_hil.rig.protocol (read from the DBC), never from literals: in the emulated rig's
    modules no ``&`` or ``%`` by a number, and no verdict spelt as a string."""
    verdicts = {v for name, v in vars(protocol).items()
                if name.startswith(("CHECK_", "COUNTER_")) and isinstance(v, str)}
    rig = Path(protocol.__file__).parent
    found = []
    for name in ("emulator", "firmware", "schedules", "serve"):
        path = rig / f"{name}.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if (isinstance(node, ast.BinOp) and isinstance(node.op, ast.BitAnd | ast.Mod)
                    and any(isinstance(side, ast.Constant) for side in (node.left, node.right))):
                found.append(f"{name}.py:{node.lineno}: {ast.unparse(node)}")
            elif isinstance(node, ast.Constant) and isinstance(node.value, str) \
                    and node.value in verdicts:
                found.append(f"{name}.py:{node.lineno}: {node.value!r}")
    assert not found
