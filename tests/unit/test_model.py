"""The plant model against invariants and independent calculations (docs/MODEL.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq  # type: ignore[import-untyped]

from sma_hil import config
from sma_hil.control import profiles
from sma_hil.plant import hysteresis, model

CFG = config.Config()
P = model.Params.from_config(CFG)
DT = 0.001


def run(voltage, duration_s: float, p: model.Params = P, dt: float = DT) -> np.ndarray:
    return model.simulate(p, voltage, duration_s, dt)


def col(rows: np.ndarray, name: str) -> np.ndarray:
    return rows[:, model.SIM_COLUMNS.index(name)]


def test_spring_rest_angle_from_static_balance():
    a, w, pl = CFG.arm, CFG.wire, CFG.plant
    wire_torque = a.r_p_m * math.pi * w.d_m**2 / 4 * pl.sigma0_Pa
    balance = (a.mgl_N_m * math.cos(pl.theta0_rad)
               + a.k_s_N_m_per_rad * (pl.theta0_rad - P.theta_s_rad))
    assert wire_torque == pytest.approx(balance, rel=1e-12)
    assert P.theta_s_rad == pytest.approx(-2.068, abs=1e-3)


def test_static_equilibrium_at_zero_volts():
    rows = run(lambda t: 0.0, 10.0)
    assert np.max(np.abs(col(rows, "theta_rad") - CFG.plant.theta0_rad)) < 1e-6
    assert np.max(np.abs(col(rows, "sigma_MPa") - CFG.plant.sigma0_Pa * 1e-6)) < 1e-6
    assert np.all(col(rows, "temp_C") == CFG.plant.temp0_C)


@pytest.mark.parametrize("volts", [3.0, 5.0, 8.0])
def test_heat_balance_equilibrium(volts):
    w, h = CFG.wire, CFG.heat

    def balance(temp):
        conv = (h.h0_W_per_m2_C + h.h2_W_per_m2_C3 * temp**2) * h.A_c_m2_per_m
        return volts**2 / (w.R_ohm_per_m * w.l0_m**2) - conv * (temp - h.T_inf_C)

    expected = brentq(balance, h.T_inf_C, 1000.0)
    s = model.initial_state(P)
    for _ in range(3000):
        s = model.step(P, s, volts, 0.05)
    assert s.temp_C == pytest.approx(expected, abs=0.1)


def _first(mask: np.ndarray) -> int:
    idx = np.flatnonzero(mask)
    assert idx.size, "event never happens"
    return int(idx[0])


def test_transformation_temperatures_and_rise():
    w = CFG.wire
    theta0 = CFG.plant.theta0_rad
    rows = run(profiles.voltage_profile("switching-step:high=7,low=7,t_high=40,t_low=40"), 90.0)
    xi, temp, sigma, theta = (col(rows, n) for n in ("xi", "temp_C", "sigma_MPa", "theta_rad"))
    start = _first(xi < 1 - 1e-9)
    onset = w.A_s_C + sigma[start - 1] * 1e6 / w.C_A_Pa_per_C
    assert temp[start - 1] <= onset + 0.5
    assert temp[start] >= onset - 0.5
    assert np.all(theta[:start] < theta0 + 0.02), "the arm rises before the transformation"
    assert theta[int(40 / DT)] > theta0 + 1.0
    cut = int(40 / DT)
    back = cut + _first(np.diff(xi[cut:]) > 1e-12) + 1
    onset = w.M_s_C + sigma[back - 1] * 1e6 / w.C_M_Pa_per_C
    assert temp[back] <= onset + 0.5
    assert temp[back - 1] >= onset - 0.5
    assert np.all(theta[cut:back] > theta[cut] - 0.05), "the arm falls before M_s"


def test_figure4_constant_7V():
    theta0 = CFG.plant.theta0_rad
    rows = run(profiles.voltage_profile("switching-step:high=7,low=7,t_high=40,t_low=40"), 100.0)
    theta = col(rows, "theta_rad")
    rise = _first(theta > theta0 + 0.05) * DT
    assert 7.0 <= rise <= 13.0
    assert 0.2 <= theta[int(40 / DT)] <= 0.6
    assert np.max(np.abs(np.diff(theta[int(35 / DT):int(40 / DT)]))) < 1e-5, "not settled"
    assert theta[-1] == pytest.approx(theta0, abs=0.02)


def _partial_cycle() -> np.ndarray:
    """Heat at 7 V to mid-stroke, cool to a partial return, heat again, cool fully."""
    def volts(t: float) -> float:
        return 7.0 if t < 13.0 or 18.0 <= t < 30.0 else 0.0
    return run(volts, 70.0)


def test_hysteresis_monotone_branches():
    """Substep by substep: on the heating branch xi never rises, on the cooling branch it never
    falls; the direction turns only where the effective temperature reverses, and each turn
    pushes the point it turned at (or the stack wipes out in the same substep)."""
    h = CFG.plant.max_substep_s
    s = model.initial_state(P)
    branches = set()
    for k in range(int(70 / h)):
        t = k * h
        power = model.joule_power(P, 7.0 if t < 13.0 or 18.0 <= t < 30.0 else 0.0)
        s1 = model.substep(P, s, power, h)
        d = s1.memory.direction
        if d > 0:
            assert s1.xi <= s.xi + 1e-12, f"heating raised xi at {t:.4f} s"
        elif d < 0:
            assert s1.xi >= s.xi - 1e-12, f"cooling lowered xi at {t:.4f} s"
        if d != s.memory.direction and s.memory.direction != 0:
            tau0 = s.temp_C - s.sigma_Pa / CFG.wire.C_A_Pa_per_C
            tau1 = s1.temp_C - s1.sigma_Pa / CFG.wire.C_A_Pa_per_C
            assert (tau1 - tau0) * d >= 0, f"turned against tau at {t:.4f} s"
            top = s1.memory.turns[-1:] or [None]
            assert top[0] is None or top[0].tau_A_C == pytest.approx(tau0, abs=1e-9) or \
                len(s1.memory.turns) < len(s.memory.turns)
        branches.add(d)
        s = s1
    assert {1, -1} <= branches


def test_hysteresis_no_jump_at_reversals():
    rows = _partial_cycle()
    temp, xi = col(rows, "temp_C"), col(rows, "xi")
    dT = np.diff(temp)
    reversals = np.flatnonzero(np.sign(dT[1:]) * np.sign(dT[:-1]) < 0) + 1
    assert len(reversals) >= 3
    steps = np.abs(np.diff(xi))
    typical = np.percentile(steps[steps > 0], 99)
    for r in reversals:
        assert steps[r - 1:r + 2].max() <= max(typical, 1e-9), f"xi jumps at sample {r}"


def test_partial_cycle_is_a_minor_loop():
    rows = _partial_cycle()
    temp, xi, sigma = col(rows, "temp_C"), col(rows, "xi"), col(rows, "sigma_MPa")
    first_cool = slice(int(13 / DT), int(18 / DT))
    reheat = slice(int(18 / DT), int(30 / DT))
    assert 0.05 < xi[int(13 / DT)] < 0.95, "first heating was not partial"
    assert xi[int(18 / DT)] < 0.999, "partial cooling returned fully"
    assert xi[first_cool].max() > xi[int(13 / DT)] + 0.02, "cooling did not transform"
    # The loop encloses an area: at equal effective temperature the reheating branch
    # (transforming only at the high, austenite band) holds more martensite than the cooling
    # branch (transforming only at the low, martensite band).
    w = CFG.wire
    eff_heat = temp[reheat] - sigma[reheat] * 1e6 / w.C_A_Pa_per_C
    eff_cool = temp[first_cool] - sigma[first_cool] * 1e6 / w.C_A_Pa_per_C
    turn = temp[int(13 / DT)] - sigma[int(13 / DT)] * 1e6 / w.C_A_Pa_per_C
    grid = np.linspace(max(eff_heat.min(), eff_cool.min()), min(eff_heat.max(), turn - 1.0), 9)
    assert len(grid) and grid[-1] > grid[0]
    heat_order, cool_order = np.argsort(eff_heat), np.argsort(eff_cool)
    xi_heat = np.interp(grid, eff_heat[heat_order], xi[reheat][heat_order])
    xi_cool = np.interp(grid, eff_cool[cool_order], xi[first_cool][cool_order])
    assert np.all(xi_heat >= xi_cool - 1e-9)
    assert np.any(xi_heat > xi_cool + 0.05)


def test_substep_convergence_switching_step():
    voltage = profiles.voltage_profile("switching-step")
    base = CFG.plant.max_substep_s
    coarse = run(voltage, 30.0)
    fine_p = model.Params.from_config(CFG.replace(plant={"max_substep_s": base / 2}))
    fine = run(voltage, 30.0, fine_p)
    assert np.max(np.abs(col(coarse, "theta_rad") - col(fine, "theta_rad"))) < 1e-4


def test_stress_and_xi_consistent_with_constitutive_law():
    rows = _partial_cycle()
    w = CFG.wire
    D = (w.D_A_Pa + w.D_M_Pa) / 2
    eps0 = CFG.plant.sigma0_Pa / D + w.eps_L
    eps = col(rows, "strain")
    assert eps == pytest.approx(eps0 - CFG.arm.r_p_m / w.l0_m * (col(rows, "theta_rad")
                                                                - CFG.plant.theta0_rad))
    sigma = D * (eps - w.eps_L * col(rows, "xi")) + w.Theta_T_Pa_per_C * (
        col(rows, "temp_C") - CFG.plant.temp0_C)
    assert np.max(np.abs(sigma * 1e-6 - col(rows, "sigma_MPa"))) < 1e-6


def test_solve_stress_inside_band_has_zero_residual():
    # A point in the middle of the reverse transformation, where fixed-point iteration diverges.
    theta, temp = -0.3, 85.0
    heating = hysteresis.start(P, hysteresis.initial_memory(1.0), 1)
    sigma, xi, _ = model.solve_stress(P, theta, temp, 1.0, heating)
    assert 0.0 < xi < 1.0
    arg = math.pi * (temp - sigma / CFG.wire.C_A_Pa_per_C - P.A_s_C) / (P.A_f_C - P.A_s_C)
    assert xi == pytest.approx(0.5 * (math.cos(arg) + 1.0), abs=1e-12)
    residual = sigma - (P.D_Pa * (model.strain(P, theta) - P.eps_L * xi)
                        + P.Theta_T_Pa_per_C * (temp - P.temp0_C))
    assert abs(residual) < 1e-6


def _arm_energy(p: model.Params, s: model.PlantState) -> float:
    return (0.5 * p.I_e_kg_m2 * s.omega_rad_s**2 + p.mgl_N_m * math.sin(s.theta_rad)
            + 0.5 * p.k_s_N_m_per_rad * (s.theta_rad - p.theta_s_rad) ** 2)


def test_energy_balance_of_the_arm():
    """Work done by the wire = change of kinetic, gravity and spring energy + damping loss."""
    h = 2e-5  # a fine substep, so the first-order scheme's energy error is small
    fine = model.Params.from_config(CFG.replace(plant={"max_substep_s": h}))
    power = model.joule_power(fine, 9.0)
    s = model.initial_state(fine)
    energy0 = _arm_energy(fine, s)
    work = damping = 0.0
    for _ in range(int(8.0 / h)):
        s0, s = s, model.substep(fine, s, power, h)
        dtheta = s.theta_rad - s0.theta_rad
        work += fine.r_p_m * fine.A_w_m2 * s0.sigma_Pa * dtheta
        damping += fine.c_N_m_s_per_rad * s.omega_rad_s * dtheta
    assert s.theta_rad > CFG.plant.theta0_rad + 1.0, "the arm did not move"
    assert work > 0.05
    assert _arm_energy(fine, s) - energy0 + damping == pytest.approx(work, rel=2e-3)


def _state_at(volts, t_s: float) -> model.PlantState:
    s = model.initial_state(P)
    for k in range(int(round(t_s / DT))):
        s = model.step(P, s, volts(k * DT), DT)
    return s


def _partial(t: float) -> float:
    return 7.0 if t < 13.0 or 18.0 <= t < 30.0 else 0.0


def _estimate(s: model.PlantState, y: np.ndarray) -> model.PlantState:
    """The plant state at the estimator's coordinates y = (theta, omega, T, xi_offset): the
    stress solved on the memory's branch shifted by the offset."""
    theta, omega, temp, off = y
    sigma, xi, mem = model.solve_stress(P, theta, temp, s.xi, s.memory, off)
    return model.PlantState(theta, omega, sigma, temp, xi, mem)


def _y_after(s: model.PlantState, y: np.ndarray, volts: float) -> np.ndarray:
    n = model.step(P, _estimate(s, y), volts, DT, xi_offset=y[3])
    return np.array([n.theta_rad, n.omega_rad_s, n.temp_C, y[3]])


@pytest.mark.parametrize("case,t_s,direction,moving,off", [
    ("heating band", 12.0, 1, True, 0.0), ("cooling band", 17.5, -1, True, 0.0),
    ("heating band, off the branch", 12.0, 1, True, -0.03),
    ("held heating", 18.5, 1, False, 0.0), ("held cooling", 13.5, -1, False, 0.0),
])
def test_step_jacobian_matches_central_differences(case, t_s, direction, moving, off):
    """The estimator's step over its coordinates (theta, omega, T, xi_offset) in the heating
    and cooling bands of a partial cycle, off the branch, and on the flat branches inside its
    minor loop (reheating below the austenite band, cooling above the martensite one)."""
    s0 = _state_at(_partial, t_s)
    volts = _partial(t_s)
    y = np.array([s0.theta_rad, s0.omega_rad_s, s0.temp_C, off])
    s = _estimate(s0, y)
    assert 0.02 < s.xi < 0.98
    tangent = model.stress_tangent(P, s, off)
    new, jac = model.step_with_jacobian(P, s, volts, DT, off, tangent)
    assert new == model.step(P, s, volts, DT, xi_offset=off)
    assert new.memory.direction == direction and (new.xi != s.xi) == moving, case
    steps = np.array([1e-7, 1e-4, 1e-4, 1e-6])
    fd = np.column_stack([(_y_after(s, y + e, volts) - _y_after(s, y - e, volts)) / (2 * e[j])
                          for j, e in enumerate(np.diag(steps))])
    rel = np.linalg.norm(np.array(jac) - fd, axis=0) / np.linalg.norm(fd, axis=0)
    assert np.all(rel < 1e-4), rel


def test_stress_tangent_matches_central_differences():
    """d(sigma)/d(theta, T, xi_offset) on a transforming branch, on a flat one and where xi is
    clamped at 0 (where the offset has no effect)."""
    for t_s, off in ((12.0, 0.0), (13.5, 0.0), (12.0, 0.01), (40.0, -0.2)):
        s0 = _state_at(_partial if t_s < 40 else (lambda t: 9.0), t_s)
        y = np.array([s0.theta_rad, 0.0, s0.temp_C, off])
        s = _estimate(s0, y)
        tangent = model.stress_tangent(P, s, off)
        fd = []
        for j, h in ((0, 1e-7), (2, 1e-4), (3, 1e-6)):
            e = np.zeros(4)
            e[j] = h
            fd.append((_estimate(s, y + e).sigma_Pa - _estimate(s, y - e).sigma_Pa) / (2 * h))
        assert tangent == pytest.approx(fd, rel=1e-5, abs=1.0), (t_s, off)
        if t_s == 40.0:
            assert s.xi == 0.0 and tangent[2] == 0.0


def test_an_offset_estimate_moves_beside_its_branch():
    """An estimate corrected off the branch (xi 0.02 above it) moves along beside it with the
    offset; the plant's own step (no offset) would snap it back onto the branch."""
    s = _state_at(_partial, 12.0)
    sigma, xi, mem = model.solve_stress(P, s.theta_rad, s.temp_C, 1.0, s.memory, 0.02)
    assert mem == s.memory and xi > s.xi
    off = s._replace(xi=xi, sigma_Pa=sigma)

    def offset_of(state: model.PlantState) -> float:
        b = state.memory.branch
        return state.xi - hysteresis.branch_value(P, b, hysteresis.tau(
            P, b.direction, state.temp_C, state.sigma_Pa))[0]

    assert offset_of(off) == pytest.approx(0.02, abs=1e-9)
    moved = model.step(P, off, 7.0, DT, xi_offset=0.02)
    assert moved.xi < off.xi
    assert offset_of(moved) == pytest.approx(0.02, abs=1e-9)
    assert abs(offset_of(model.step(P, off, 7.0, DT))) < 1e-9


def _turned(direction: int, tau_turn_C: float, xi_turn: float) -> hysteresis.Memory:
    """The memory after the major curve of ``-direction`` reversed at ``tau_turn_C`` (both
    effective temperatures; no stress), its turning point given ``xi_turn``."""
    first = hysteresis.start(P, hysteresis.initial_memory(1.0 if direction < 0 else 0.0),
                             -direction)
    return hysteresis.reverse(P, first, tau_turn_C, tau_turn_C, xi_turn)


def _at(tau_C: float, mem: hysteresis.Memory) -> model.PlantState:
    """A state whose effective temperatures are ``tau_C`` (no stress) with memory ``mem``."""
    return model.PlantState(0.0, 0.0, 0.0, tau_C, 0.5, mem)


def test_an_offset_from_a_temperature_error_follows_the_slope_to_the_end():
    """The truth 0.1 degC behind the filter on the heating major curve: the true offset of xi
    is F(tau - 0.1) - F(tau). Carried through the second half of the band with
    :func:`model.offset_contraction`, the filter's offset follows it to first order and is 0
    at A_f, where the truth has transformed too; in the first half, where that error grows,
    nothing contracts."""
    mem = hysteresis.start(P, hysteresis.initial_memory(1.0), 1)
    mid = 0.5 * (P.A_s_C + P.A_f_C)

    def true_offset(tau_C: float) -> float:
        return hysteresis.curve_A(P, tau_C - 0.1)[0] - hysteresis.curve_A(P, tau_C)[0]

    assert model.offset_contraction(P, _at(P.A_s_C + 1.0, mem), _at(P.A_s_C + 2.0, mem)) == 1.0
    taus = np.linspace(mid, P.A_f_C, 41)
    off = true_offset(mid)
    for t0, t1 in zip(taus[:-1], taus[1:], strict=True):
        off *= model.offset_contraction(P, _at(t0, mem), _at(t1, mem))
        assert off == pytest.approx(true_offset(t1), abs=0.03 * true_offset(mid))
    assert off == 0.0


@pytest.mark.parametrize("direction,tau_turn_C,taus", [
    (-1, 73.0, np.linspace(52.0, 42.0, 21)), (+1, 47.0, np.linspace(68.0, 78.0, 21)),
])
def test_an_offset_from_a_turning_point_shrinks_no_faster_than_its_error(direction, tau_turn_C,
                                                                          taus):
    """A filter whose turning point's xi is 0.03 off sits on the wrong branch toward the major
    end; the true offset is the difference of the two branches. The contracted offset never
    falls below it, and both reach 0 at the end, where the branches meet."""
    curve = hysteresis.curve_A if direction < 0 else hysteresis.curve_M
    xi_true = curve(P, tau_turn_C)[0]
    true_b = _turned(direction, tau_turn_C, xi_true).branch
    mem = _turned(direction, tau_turn_C, xi_true + 0.03 * direction)

    def true_offset(tau_C: float) -> float:
        return (hysteresis.branch_value(P, true_b, tau_C)[0]
                - hysteresis.branch_value(P, mem.branch, tau_C)[0])

    off = true_offset(taus[0])
    assert abs(off) > 0.02
    for t0, t1 in zip(taus[:-1], taus[1:], strict=True):
        off *= model.offset_contraction(P, _at(t0, mem), _at(t1, mem))
        assert abs(off) >= abs(true_offset(t1)) - 1e-12 and off * true_offset(taus[0]) >= 0
    assert off == 0.0 and true_offset(taus[-1]) == pytest.approx(0.0, abs=1e-12)


def test_an_offset_on_a_branch_toward_a_turning_point_is_kept():
    """Inside a minor loop (a branch whose target is a turning point) and across a change of
    branch, the offset is carried unchanged."""
    outer = _turned(-1, 75.0, hysteresis.curve_A(P, 75.0)[0])
    inner = hysteresis.reverse(P, outer, 50.0, 50.0, hysteresis.branch_value(
        P, outer.branch, 50.0)[0])
    assert len(inner.turns) == 2 and inner.branch.direction > 0
    assert model.offset_contraction(P, _at(70.0, inner), _at(71.0, inner)) == 1.0
    assert model.offset_contraction(P, _at(70.0, outer), _at(71.0, inner)) == 1.0


def test_pwm_duty_volts_round_trip():
    for volts in (0.0, 0.5, 7.0, 11.99, 12.0):
        assert model.duty_to_volts(P, model.volts_to_duty(P, volts)) == pytest.approx(volts)
    assert model.volts_to_duty(P, -3.0) == 0.0
    assert model.volts_to_duty(P, 20.0) == 1.0
    # the mean heating power of the duty equals that of the voltage
    duty = model.volts_to_duty(P, 7.0)
    assert duty * model.joule_power(P, P.V_supply_V) == pytest.approx(model.joule_power(P, 7.0))
