"""Protocol codec cost per control cycle: encode + decode + check of one ENCODER and one PWM_CMD.

One cycle is the wire work of a sample on both ends: the rig encodes ENCODER, the host decodes
and checks it (length, crc, counter), the host encodes PWM_CMD, the rig decodes and checks it.
The same work is timed with cantools' own Message.encode / Message.decode (default options)
plus the same crc and counter steps, side by side in the same run, as the peer. Prints medians
over repeated batches in microseconds per cycle, and the peer ratio. Target: <= 10 us a cycle.

    python tools/bench/protocol.py [--cycles N] [--repeats R]
"""

from __future__ import annotations

import argparse
import statistics
import time

from sma_hil.rig import protocol


def sma_hil_cycle(codec: protocol.Codec):
    """One cycle with sma_hil.rig.protocol; returns the callable and its trackers."""
    enc, pwm = codec["ENCODER"], codec["PWM_CMD"]
    enc_id, pwm_id = enc.frame_id, pwm.frame_id
    host_t, rig_t = enc.counter_tracker(), pwm.counter_tracker()

    def cycle(k: int) -> None:
        data = enc.encode({"counts": -1000 + (k & 255), "rig_time_us": k * 1000,
                           "pwm_active": 1, "fault": 0, "lockstep": 0}, k)
        got = codec.decode(enc_id, data)
        if not isinstance(got, protocol.Decoded) or got.counter is None or \
                host_t.classify(got.counter) not in protocol.COUNTER_ACCEPTED:
            raise AssertionError("ENCODER rejected")
        cmd = pwm.encode({"duty": 0.25, "enable": 1, "answers_seq": k}, k)
        got = codec.decode(pwm_id, cmd)
        if not isinstance(got, protocol.Decoded) or got.counter is None or \
                rig_t.classify(got.counter) not in protocol.COUNTER_ACCEPTED:
            raise AssertionError("PWM_CMD rejected")

    return cycle


def cantools_cycle(codec: protocol.Codec):
    """The same cycle with cantools' Message.encode / decode and the same crc and counter."""
    db = codec.db
    enc_m, pwm_m = db.get_message_by_name("ENCODER"), db.get_message_by_name("PWM_CMD")
    enc_pre, pwm_pre = (protocol.crc8_update(protocol.CRC8_INIT,
                                             codec[name].data_id.to_bytes(2, "little"))
                        for name in ("ENCODER", "PWM_CMD"))
    xor = protocol.CRC8_XOR_OUT
    host_t, rig_t = protocol.CounterTracker(), protocol.CounterTracker()

    def protect(pre: int, data: bytes) -> bytes:
        return bytes((protocol.crc8_update(pre, data[1:]) ^ xor,)) + data[1:]

    def check(pre: int, data: bytes) -> bool:
        return len(data) == 8 and protocol.crc8_update(pre, data[1:]) ^ xor == data[0]

    def cycle(k: int) -> None:
        data = protect(enc_pre, enc_m.encode(
            {"crc": 0, "counter": k & 15, "counts": -1000 + (k & 255),
             "rig_time_us": (k * 1000) & 0x1FFFFFFF, "pwm_active": 1, "fault": 0,
             "lockstep": 0}))
        if not check(enc_pre, data):
            raise AssertionError("ENCODER rejected")
        values = enc_m.decode(data)
        assert isinstance(values, dict)         # a plain message, no container
        counter = values["counter"]
        if not isinstance(counter, int) or host_t.classify(counter) not in \
                protocol.COUNTER_ACCEPTED:
            raise AssertionError("ENCODER rejected")
        cmd = protect(pwm_pre, pwm_m.encode(
            {"crc": 0, "counter": k & 15, "duty": 0.25, "enable": 1,
             "answers_seq": k & 0xFFFF}))
        if not check(pwm_pre, cmd):
            raise AssertionError("PWM_CMD rejected")
        values = pwm_m.decode(cmd)
        assert isinstance(values, dict)
        counter = values["counter"]
        if not isinstance(counter, int) or rig_t.classify(counter) not in \
                protocol.COUNTER_ACCEPTED:
            raise AssertionError("PWM_CMD rejected")

    return cycle


def time_batch(make_cycle, codec: protocol.Codec, cycles: int) -> float:
    """Microseconds per cycle over one batch (fresh counter trackers)."""
    cycle = make_cycle(codec)
    t0 = time.perf_counter()
    for k in range(cycles):
        cycle(k)
    return (time.perf_counter() - t0) / cycles * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=20000, help="cycles per batch")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    codec = protocol.load()
    t_ours, t_peer = [], []
    for _ in range(args.repeats):       # interleaved, so both see the same machine load
        t_ours.append(time_batch(sma_hil_cycle, codec, args.cycles))
        t_peer.append(time_batch(cantools_cycle, codec, args.cycles))
    m_ours, m_peer = statistics.median(t_ours), statistics.median(t_peer)
    print("protocol codec: encode + decode + check of one ENCODER and one PWM_CMD per cycle")
    print(f"  sma_hil.rig.protocol  us/cycle: median {m_ours:.2f}  min {min(t_ours):.2f}  "
          f"max {max(t_ours):.2f}  ({args.repeats} x {args.cycles} cycles)")
    print(f"  cantools          us/cycle: median {m_peer:.2f}  min {min(t_peer):.2f}  "
          f"max {max(t_peer):.2f}")
    print(f"  peer ratio (cantools / sma_hil): {m_peer / m_ours:.1f}x;  "
          f"target <= 10 us/cycle: {'met' if m_ours <= 10 else 'MISSED'}")


if __name__ == "__main__":
    main()
