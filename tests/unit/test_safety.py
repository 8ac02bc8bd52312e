"""The safety supervisor: the clamp, the trips, and the heat bound (the heat balance under the
commanded voltage alone)."""

from __future__ import annotations

import math
import random

import pytest
from scipy.optimize import brentq  # type: ignore[import-untyped]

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
    with pytest.raises(ValueError, match="unknown trip cause 'overheated'"):
        sup.trip("overheated", "not a cause the log knows")
    assert sup.tripped is None and sup.detail == ""


V_MAX = CFG.safety.V_max_V


def clamp_cases(v_max: float) -> list[tuple[float, float, bool]]:
    """(request, what the clamp must send, whether it counts as clamped) for a V_max of
    ``v_max``: non-finite and non-positive requests are 0 V, +inf and everything above V_max
    is V_max, the rest goes through unchanged."""
    below, above = math.nextafter(v_max, 0.0), math.nextafter(v_max, math.inf)
    return [
        (math.nan, 0.0, False), (-math.nan, 0.0, False), (math.inf, v_max, True),
        (-math.inf, 0.0, False), (-1.0, 0.0, False), (-1e-300, 0.0, False),
        (-0.0, 0.0, False), (0.0, 0.0, False), (5e-324, 5e-324, False),
        (v_max / 3, v_max / 3, False), (below, below, False), (v_max, v_max, False),
        (above, v_max, True), (v_max * 1.5, v_max, True), (1e308, v_max, True),
    ]


CLAMP_CASES = clamp_cases(V_MAX)


@pytest.mark.parametrize("v_max", [V_MAX, 4.0, 12.0])
@pytest.mark.parametrize("case", range(len(CLAMP_CASES)),
                         ids=[repr(c[0]) for c in CLAMP_CASES])
def test_the_clamp_sends_exactly_zero_the_request_or_v_max(case, v_max):
    """Every request's exact answer (a positive zero, never -0.0), for the shipped V_max and
    others; ``clamped`` counts the requests above V_max and nothing else."""
    request_V, sent_V, counted = clamp_cases(v_max)[case]
    sup = Supervisor(CFG.safety.__class__(V_max_V=v_max))
    got = sup.clamp(request_V)
    assert got == sent_V and math.copysign(1.0, got) == 1.0, (request_V, got)
    assert sup.clamped == (1 if counted else 0)
    assert sup.tripped is None


@pytest.mark.parametrize("request_V", [c[0] for c in CLAMP_CASES],
                         ids=[repr(c[0]) for c in CLAMP_CASES])
def test_a_tripped_supervisor_sends_zero_for_every_request(request_V):
    sup = Supervisor(CFG.safety)
    assert sup.trip("bus_error", "test")
    assert sup.clamp(request_V) == 0.0
    assert sup.clamped == 0


def test_the_clamped_count_adds_up_over_a_sequence():
    rng = random.Random("clamped count")
    requests = [rng.choice((math.nan, math.inf, -math.inf, rng.uniform(-20.0, 20.0)))
                for _ in range(2000)]
    sup = Supervisor(CFG.safety)
    sent = [sup.clamp(v) for v in requests]
    assert sup.clamped == sum(1 for v in requests if v > V_MAX)
    for v, s in zip(requests, sent, strict=True):
        assert s == (min(v, V_MAX) if v > 0.0 else 0.0)


@pytest.mark.parametrize("with_bound", [False, True], ids=["no heat bound", "bound below"])
@pytest.mark.parametrize("t_max", [60.0, CFG.safety.T_max_C])
def test_the_estimate_above_t_max_trips_whatever_the_heat_bound(with_bound, t_max):
    """The estimated temperature trips on its own: without a heat bound, and with one that is
    still below T_max (a wire cooled worse than the model: the bound reads low)."""
    limits = CFG.safety.__class__(T_max_C=t_max)
    bound = HeatBound(P, DT) if with_bound else None
    sup = Supervisor(limits, bound)
    assert not sup.check_estimate(t_max, True, True), "T_max itself is allowed"
    assert not sup.check_estimate(math.nextafter(t_max, 0.0), True, True)
    assert sup.tripped is None
    assert sup.check_estimate(math.nextafter(t_max, math.inf), True, True)
    assert sup.tripped == "over_temperature"
    assert sup.detail.startswith("estimated wire temperature") and "heat balance" not in \
        sup.detail
    assert sup.clamp(5.0) == 0.0
    assert not sup.check_estimate(t_max + 50.0, True, True), "a trip latches once"


@pytest.mark.parametrize("with_bound", [False, True])
def test_a_nan_estimate_trips_over_temperature(with_bound):
    sup = Supervisor(CFG.safety, HeatBound(P, DT) if with_bound else None)
    assert sup.check_estimate(math.nan, True, True)
    assert sup.tripped == "over_temperature"


def test_the_heat_bound_trips_only_past_t_max_and_names_the_estimate():
    limits = CFG.safety.__class__(T_max_C=60.0)
    bound = HeatBound(P, DT)
    sup = Supervisor(limits, bound)
    bound.temp_C = 60.0
    assert not sup.check_estimate(30.0, True, True)
    bound.temp_C = math.nextafter(60.0, math.inf)
    assert sup.check_estimate(30.0, True, True) and sup.tripped == "over_temperature"
    bound.temp_C = math.nan
    other = Supervisor(limits, bound)
    assert other.check_estimate(30.0, True, True), "a NaN bound is not below T_max"


@pytest.mark.parametrize("limit", [1, 2, 5, CFG.safety.innovation_fail_count])
def test_divergence_trips_on_exactly_the_configured_run_of_failures(limit):
    """``limit`` consecutive measured failures trip; an accepted sample starts the count
    again; an unmeasured sample (predict only) neither counts nor resets."""
    sup = Supervisor(CFG.safety.__class__(innovation_fail_count=limit))
    for _ in range(3):
        for _ in range(limit - 1):
            assert not sup.check_estimate(30.0, False, True)
            assert not sup.check_estimate(30.0, False, False)
        assert sup.consecutive_failures == limit - 1
        assert not sup.check_estimate(30.0, True, True)
        assert sup.consecutive_failures == 0
    for _ in range(limit - 1):
        assert not sup.check_estimate(30.0, False, True)
    assert sup.tripped is None
    assert sup.check_estimate(30.0, False, True)
    assert sup.tripped == "estimator_divergence"
    assert f"on {limit} consecutive" in sup.detail


def test_trip_latches_the_first_cause_and_its_detail():
    sup = Supervisor(CFG.safety)
    assert (sup.tripped, sup.detail, sup.clamped, sup.consecutive_failures) == (None, "", 0, 0)
    assert sup.trip("rig_fault", "first")
    assert not sup.trip("bus_error", "second")
    assert (sup.tripped, sup.detail) == ("rig_fault", "first")


@pytest.mark.parametrize("cause", ["over_temperature", "encoder_timeout",
                                   "estimator_divergence", "rig_fault", "bus_error"])
def test_every_documented_cause_trips(cause):
    sup = Supervisor(CFG.safety)
    assert sup.trip(cause, "x") and sup.tripped == cause


def test_silence_at_a_given_limit_trips_only_past_it():
    sup = Supervisor(CFG.safety)
    assert not sup.check_silence(1.0, limit_s=1.0)
    assert not sup.check_silence(math.inf, limit_s=math.nan)
    assert sup.tripped is None
    assert sup.check_silence(math.nextafter(1.0, 2.0), limit_s=1.0)
    assert sup.detail == "no valid ENCODER frame for 1000 ms"
