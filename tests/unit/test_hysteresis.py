"""The hysteresis memory (return-point memory, wiping out) against its defining properties and
against the major curves computed here independently, on the wire alone under a prescribed
temperature and stress (model.wire_step) and in the full plant (model.step)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sma_hil import config
from sma_hil.plant import hysteresis, model

CFG = config.Config()
P = model.Params.from_config(CFG)
W = CFG.wire
SIGMA = 120e6


def _major(tau: float, start: float, end: float) -> float:
    """A Liang-Rogers major curve: 1 below ``start``, 0 above ``end``, a half cosine between."""
    if tau <= start:
        return 1.0
    if tau >= end:
        return 0.0
    return 0.5 * (math.cos(math.pi * (tau - start) / (end - start)) + 1.0)


def major_F(temp_C: float, sigma_Pa: float) -> float:
    """The heating major curve, from the configuration's figures (Liang and Rogers)."""
    return _major(temp_C - sigma_Pa / W.C_A_Pa_per_C, W.A_s_C, W.A_f_C)


def major_G(temp_C: float, sigma_Pa: float) -> float:
    """The cooling major curve."""
    return _major(temp_C - sigma_Pa / W.C_M_Pa_per_C, W.M_f_C, W.M_s_C)


class Wire:
    """The wire alone, driven through temperatures (and stresses) in small steps."""

    def __init__(self, sigma_Pa: float = SIGMA) -> None:
        self.mem = hysteresis.initial_memory(1.0)
        self.xi = 1.0
        self.temp_C = 20.0
        self.sigma_Pa = sigma_Pa

    def go(self, temp_C: float, sigma_Pa: float | None = None, steps: int = 200) -> float:
        sigma_to = self.sigma_Pa if sigma_Pa is None else sigma_Pa
        for k in range(1, steps + 1):
            t = self.temp_C + (temp_C - self.temp_C) * k / steps
            s = self.sigma_Pa + (sigma_to - self.sigma_Pa) * k / steps
            t_prev = self.temp_C + (temp_C - self.temp_C) * (k - 1) / steps
            s_prev = self.sigma_Pa + (sigma_to - self.sigma_Pa) * (k - 1) / steps
            self.xi, self.mem = model.wire_step(P, self.mem, self.xi, t_prev, s_prev, t, s)
        self.temp_C, self.sigma_Pa = temp_C, sigma_to
        return self.xi


def test_heating_and_cooling_from_the_major_curves_follow_them():
    wire = Wire()
    for temp in np.linspace(20.0, 110.0, 91)[1:]:
        assert wire.go(float(temp), steps=5) == pytest.approx(major_F(float(temp), SIGMA),
                                                              abs=1e-12)
    assert wire.xi == 0.0
    for temp in np.linspace(110.0, 20.0, 91)[1:]:
        assert wire.go(float(temp), steps=5) == pytest.approx(major_G(float(temp), SIGMA),
                                                              abs=1e-12)
    assert wire.xi == 1.0 and wire.mem.turns == ()


def test_a_dither_inside_a_band_returns_xi_to_the_same_value():
    """84 -> 83 -> 84 degC at 120 MPa, 1000 times, in the heating band; then 58 -> 59 -> 58 in
    the cooling band. The earlier rescaling rule took xi from 0.60 to 0.07 in ten cycles."""
    wire = Wire()
    xi0 = wire.go(84.0)
    assert 0.3 < xi0 < 0.9 and xi0 == pytest.approx(major_F(84.0, SIGMA), abs=1e-12)
    for _ in range(1000):
        wire.go(83.0, steps=7)
        wire.go(84.0, steps=7)
    assert abs(wire.xi - xi0) < 1e-9
    assert len(wire.mem.turns) <= 2
    # heating on from 84 continues on the major curve, as if the dither had never been
    assert wire.go(86.0) == pytest.approx(major_F(86.0, SIGMA), abs=1e-12)
    wire.go(110.0)
    xi1 = wire.go(58.0)
    assert 0.2 < xi1 < 0.9
    for _ in range(1000):
        wire.go(59.0, steps=7)
        wire.go(58.0, steps=7)
    assert abs(wire.xi - xi1) < 1e-9
    assert wire.go(56.0) == pytest.approx(major_G(56.0, SIGMA), abs=1e-12)


def test_a_minor_loop_closes_exactly_at_its_start_and_continues_on_the_enclosing_branch():
    wire = Wire()
    xi_start = wire.go(84.0)                      # on F
    xi_low = wire.go(58.0)                        # cooling into the M band: xi rises
    assert xi_low > xi_start + 0.05
    assert len(wire.mem.turns) == 1
    # reheating: the branch from (58, xi_low) toward the turning point at 84
    xi_mid = wire.go(80.0)
    assert xi_start < xi_mid < xi_low
    assert wire.go(84.0, steps=50) == pytest.approx(xi_start, abs=1e-12)
    assert wire.mem.turns == ()                   # wiped out at its start
    for temp in (85.0, 87.0, 90.0):               # and on along the enclosing branch, F itself
        assert wire.go(temp) == pytest.approx(major_F(temp, SIGMA), abs=1e-12)


def test_nested_loops_close_in_turn_and_a_large_excursion_wipes_them_all():
    wire = Wire()
    wire.go(87.0)
    marks = []
    for low, high in ((55.0, 85.0), (57.0, 83.0), (59.0, 81.0)):
        marks.append((wire.temp_C, wire.xi))
        wire.go(low)
        wire.go(high)
    assert len(wire.mem.turns) == 6
    turns = wire.mem.turns
    maxima = [t.tau_A_C for t in turns[0::2]]
    minima = [t.tau_M_C for t in turns[1::2]]
    assert maxima == sorted(maxima, reverse=True) and minima == sorted(minima)
    # each inner loop closes at the turning point it started from
    for temp, xi in reversed(marks):
        assert wire.go(temp, steps=80) == pytest.approx(xi, abs=1e-12)
    assert wire.mem.turns == ()
    wire.go(95.0)
    assert wire.xi == pytest.approx(major_F(95.0, SIGMA), abs=1e-12)


def test_full_cycles_reach_zero_and_one_and_leave_no_memory():
    wire = Wire()
    for _ in range(5):
        assert wire.go(120.0) == 0.0
        assert wire.go(20.0) == 1.0
        assert wire.mem.turns == () and wire.mem.dropped == 0


def test_stress_alone_transforms_the_wire():
    """At a constant temperature between the bands, raising the stress lowers tau: the
    direction is that of the effective temperature, not of T, and the forward transformation
    follows G."""
    wire = Wire(sigma_Pa=50e6)
    wire.go(110.0)
    assert wire.xi == 0.0
    wire.go(60.0)
    assert wire.xi == 0.0
    xi = wire.go(60.0, sigma_Pa=120e6)
    assert wire.mem.direction == -1
    assert xi == pytest.approx(major_G(60.0, 120e6), abs=1e-12) and 0.1 < xi < 0.9
    back = wire.go(60.0, sigma_Pa=50e6)           # unloading: a reversal; no reverse band yet
    assert wire.mem.direction == 1 and back == pytest.approx(xi, abs=1e-12)


def test_an_overflowing_stack_drops_inner_pairs_and_keeps_the_branches_monotone():
    wire = Wire()
    wire.go(90.0)
    highs = np.linspace(89.0, 79.0, 40)
    lows = np.linspace(54.0, 63.0, 40)
    previous = wire.xi
    for low, high in zip(lows, highs, strict=True):
        xi_low = wire.go(float(low), steps=20)
        assert xi_low >= previous - 1e-15             # cooling never lowered it
        previous = wire.go(float(high), steps=20)
        assert previous <= xi_low + 1e-15             # heating never raised it
        assert 0.0 <= previous <= 1.0
    assert len(wire.mem.turns) <= hysteresis.MAX_TURNS
    assert wire.mem.dropped > 0


def _equilibrium_volts(temp_C: float) -> float:
    """The voltage whose heat balance holds the wire at ``temp_C`` (the heat equation solved
    for the Joule power)."""
    h = CFG.heat
    loss = (h.h0_W_per_m2_C + h.h2_W_per_m2_C3 * temp_C**2) * h.A_c_m2_per_m * (temp_C - h.T_inf_C)
    return math.sqrt(loss * W.R_ohm_per_m) * W.l0_m


def test_a_dithering_plant_does_not_ratchet():
    """A controller holding a position dithers the voltage: the temperature wiggles inside the
    heating band, the direction reverses at every wiggle, and xi stays where the largest
    effective temperature reached put it on the heating curve (with the earlier rescaling
    rule it crept down at every wiggle)."""
    dt = 0.001
    s = model.initial_state(P)
    for _ in range(int(13 / dt)):
        s = model.step(P, s, 7.0, dt)
    hold = _equilibrium_volts(s.temp_C)
    for _ in range(int(5 / dt)):
        s = model.step(P, s, hold, dt)
    assert 0.2 < s.xi < 0.9
    tau_max, temps, reversals, direction = -math.inf, [], 0, s.memory.direction
    for k in range(int(5 / dt)):
        s = model.step(P, s, hold + (0.05 if (k // 10) % 2 else -0.05), dt)
        tau_max = max(tau_max, s.temp_C - s.sigma_Pa / W.C_A_Pa_per_C)
        temps.append(s.temp_C)
        reversals += s.memory.direction != direction
        direction = s.memory.direction
    assert np.ptp(temps[1000:]) > 1e-3 and reversals > 200, "no dither"
    assert len(s.memory.turns) <= 2
    assert s.xi == pytest.approx(major_F(tau_max + s.sigma_Pa / W.C_A_Pa_per_C, s.sigma_Pa),
                                 abs=1e-4)
