"""The safety supervisor's heat bound: the heat balance under the commanded voltage alone."""

from __future__ import annotations

import math
import random

import pytest
from scipy.optimize import brentq

from sma_hil import config
from sma_hil.control.safety import HeatBound, Supervisor
from sma_hil.plant import model

CFG = config.Config()
P = model.Params.from_config(CFG)
DT = 1e-3


def test_the_bound_is_the_plants_temperature_under_any_voltages():
    """The plant's heat balance does not depend on the mechanics, so the full model's
    temperature and the bound agree to the bit for the same voltages."""
    rng = random.Random(3)
    bound, s = HeatBound(P, DT), model.initial_state(P)
    for _ in range(5000):
        volts = rng.choice((0.0, rng.uniform(0.0, 12.0)))
        bound.advance(volts)
        s = model.step(P, s, volts, DT)
        assert bound.temp_C == s.temp_C


@pytest.mark.parametrize("volts", [3.0, 7.0])
def test_the_bound_settles_where_heating_balances_convection(volts):
    """Steady state: Joule power equals convection, h(T) A_c (T - T_inf), solved by brentq."""
    h = CFG.heat

    def balance(temp_C: float) -> float:
        conv = (h.h0_W_per_m2_C + h.h2_W_per_m2_C3 * temp_C ** 2) * h.A_c_m2_per_m
        return model.joule_power(P, volts) - conv * (temp_C - h.T_inf_C)

    expected = brentq(balance, h.T_inf_C, 1000.0, xtol=1e-12)
    bound = HeatBound(P, DT)
    previous = math.inf
    for _ in range(400_000):
        bound.advance(volts)
        if abs(bound.temp_C - previous) < 1e-12:
            break
        previous = bound.temp_C
    assert bound.temp_C == pytest.approx(expected, abs=1e-6)


def test_the_supervisor_trips_on_the_bound_with_the_estimate_below_t_max():
    limits = CFG.safety.__class__(T_max_C=60.0)
    bound = HeatBound(P, DT)
    sup = Supervisor(limits, bound)
    without = Supervisor(limits)
    while bound.temp_C <= 60.0:
        assert not sup.check_estimate(30.0, True, True)
        assert not without.check_estimate(30.0, True, True)
        bound.advance(10.0)
    assert sup.check_estimate(30.0, True, True) and sup.tripped == "over_temperature"
    assert "heat balance" in sup.detail and "estimated 30.0 C" in sup.detail
    assert sup.clamp(5.0) == 0.0
    assert not without.check_estimate(30.0, True, True) and without.tripped is None


def test_silence_trips_past_its_limit_and_never_on_nan():
    limits = config.Config().safety
    sup = Supervisor(limits)
    assert not sup.check_silence(math.nan)
    assert not sup.check_silence(limits.encoder_timeout_s)          # not yet past it
    assert not sup.check_silence(0.5, limit_s=1.0)                  # a longer limit (start-up)
    assert sup.tripped is None
    assert sup.check_silence(limits.encoder_timeout_s * 1.01)
    assert sup.tripped == "encoder_timeout" and "ms" in sup.detail
    assert not sup.check_silence(10.0), "a second trip must not replace the first"


def test_a_trip_cause_outside_the_list_is_a_programming_error():
    sup = Supervisor(config.Config().safety)
    with pytest.raises(ValueError):
        sup.trip("overheated", "not a cause the log knows")
    assert sup.tripped is None
