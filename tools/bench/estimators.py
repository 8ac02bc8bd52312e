"""Estimator step cost: predict + update per sample on both backends (the compiled kernel and
the Python reference, ``SMA_HIL_BACKEND``), against filterpy's ExtendedKalmanFilter.

Each filter and its filterpy peer run the same model functions (the peers call the same
transition functions, :func:`sma_hil.estimation.paper_transition` and
:func:`sma_hil.plant.model.step_with_jacobian`, and the coupled peer rebuilds its plant state
the same way) on the same default run (switching-step, 1 kHz, encoder-quantised angle), in
alternating batches so both see the same machine load. Prints the median microseconds per step,
the ratio measured side by side, a per-step p99 of our filters against the 50 us budget (5% of a
1 ms cycle), and the steps per second of an offline replay
(:func:`sma_hil.estimation.run_estimator`). Then what the shared driver costs the loop: the
per-sample medians of the correction (on the frame-to-command latency path) and the prediction
through :class:`sma_hil.estimation.Driver`, against the same calls made inline, in alternating
batches, with the ratio.

Then the plant's step on both backends, and a whole offline scenario
(:func:`sma_hil.runtime.offline.run`: plant, quantisation, coupled filter and PID, the
study's fast path) on both, against real time.

Targets (compiled): coupled <= 3 us a step and >= 30x its filterpy peer, p99 inside 50 us;
paper <= 0.5 us; plant step <= 1 us; offline scenario >= 500x real time, replay >= 300x.

    python tools/bench/estimators.py [--samples N] [--repeats R]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from sma_hil import config, estimation, kernel
from sma_hil.control import profiles
from sma_hil.estimation import coupled
from sma_hil.kernel.stepper import make_plant
from sma_hil.plant import model
from sma_hil.runtime import offline

H = np.array([[1.0, 0.0, 0.0, 0.0]])


def _h_jacobian(x: np.ndarray) -> np.ndarray:
    return H


def _hx(x: np.ndarray) -> np.ndarray:
    return x[:1]


class PaperPeer(ExtendedKalmanFilter):
    """The paper's filter written on filterpy: same f and A, filterpy's matrix algebra."""

    def __init__(self, cfg: config.Config, dt_s: float) -> None:
        super().__init__(dim_x=4, dim_z=1)
        e = cfg.estimator
        self.p = model.Params.from_config(cfg)
        self.dt = dt_s
        self.x = estimation.make_estimator(cfg, dt_s, "paper", backend="python").x.reshape(4, 1)
        self.P = np.eye(4) * e.paper_p0
        self.Q = np.eye(4) * e.paper_q
        self.R = np.array([[e.sigma_v_rad ** 2]])
        self.older = (self.x[0, 0] - dt_s * self.x[1, 0], self.x[1, 0])

    def predict_x(self, u: float = 0.0) -> None:
        x = tuple(self.x[:, 0].tolist())
        theta_older, omega_older = self.older
        self.older = (x[0], x[1])
        x1, A = estimation.paper_transition(self.p, self.dt, x, theta_older,
                                     (x[1] - omega_older) / self.dt, u)
        self.F = np.array(A)
        self.x = np.array(x1).reshape(4, 1)

    def step(self, volts: float, z: float) -> None:
        self.predict(u=volts)
        self.update(z, _h_jacobian, _hx)


class CoupledPeer(ExtendedKalmanFilter):
    """The coupled filter written on filterpy: the same model step, tangent, heat correction,
    quantisation error and state rebuild, in its six coordinates; filterpy's matrix algebra."""

    H = np.array([[1.0, 0.0, 0.0, 0.0, 0.0, 1.0]])

    def __init__(self, cfg: config.Config, dt_s: float) -> None:
        super().__init__(dim_x=6, dim_z=1)
        e = cfg.estimator
        ours = estimation.make_estimator(cfg, dt_s, "coupled", backend="python")
        assert isinstance(ours, estimation.CoupledEKF)
        self._p = model.Params.from_config(cfg)
        self.dt = dt_s
        self.s = ours.plant_state
        x, self.P = ours.full_state()
        self.x = x.reshape(6, 1)
        self.q = (e.q_theta_rad2_per_s * dt_s, e.q_omega_rad2_per_s3 * dt_s,
                  e.q_temp_C2_per_s * dt_s, e.q_h0_W2_per_m4_C2_s * dt_s)
        self.q_xi = e.q_xi
        self.bias_var = estimation.count_rad(cfg) ** 2 / 12
        self.bias_length = e.bias_length_counts * estimation.count_rad(cfg)
        self.R = np.array([[e.sigma_v_rad ** 2]])

    def predict_x(self, u: float = 0.0) -> None:
        p, dt = self._p, self.dt
        theta, omega, temp, off, dh, bias = self.x[:, 0].tolist()
        rise = temp - p.T_inf_C
        tangent = model.stress_tangent(p, self.s, off, coupled.SPREAD * np.sqrt(self.P[2, 2]))
        before = self.s
        xi = before.xi
        s, F4 = model.step_with_jacobian(p, before, u, dt, off, tangent,
                                         -dh * p.A_c_m2_per_m * rise)
        c = model.offset_contraction(p, before, s) if off else 1.0
        if c != 1.0:
            sigma, xi1, mem = model.solve_stress(p, s.theta_rad, s.temp_C, s.xi, s.memory,
                                                 c * off)
            s = s._replace(sigma_Pa=sigma, xi=xi1, memory=mem)
        self.s = s
        phi = np.exp(-abs(omega + s.omega_rad_s) * 0.5 * dt / self.bias_length)
        dT_dh = -dt * p.A_c_m2_per_m / p.m_cp_J_per_m_C
        F = np.eye(6)
        F[:4, :4] = F4
        F[2, 2] += dT_dh * dh
        F[3, 3] *= c
        F[5, 5] = phi
        shear = np.eye(6)
        shear[2, 4] = dT_dh * rise
        self.F = F @ shear
        self.Q = np.diag([self.q[0], self.q[1], self.q[2], self.q_xi * abs(s.xi - xi),
                          self.q[3], (1 - phi * phi) * self.bias_var])
        self.x = np.array([[s.theta_rad], [s.omega_rad_s], [s.temp_C], [c * off], [dh],
                           [phi * bias]])

    def step(self, volts: float, z: float) -> None:
        self.predict(u=volts)
        self.update(z, lambda x: self.H, lambda x: self.H @ x)
        theta, omega, temp, off = self.x[:4, 0].tolist()
        self.s = coupled.rebuild(self._p, self.s, theta, omega, temp, off)


def _to_batch_start(est: estimation.Estimator, peer: PaperPeer | CoupledPeer | None,
                    volts: list[float], z: list[float]) -> None:
    """The filters stepped, untimed, over the samples before a batch (``volts``, ``z``): the
    timed batch then starts from filters that track the run, as online. A fresh filter on a
    later slice of the run is far off and gates nearly every sample, a much cheaper step."""
    for v, zk in zip(volts, z, strict=True):
        est.predict(v)
        est.update(zk)
        if peer is not None:
            peer.step(v, zk)


def _time_ours(est: estimation.Estimator, volts: list[float], z: list[float]) -> float:
    predict, update = est.predict, est.update
    t0 = time.perf_counter()
    for v, zk in zip(volts, z, strict=True):
        predict(v)
        update(zk)
    return (time.perf_counter() - t0) / len(z) * 1e6


def _time_peer(peer: PaperPeer | CoupledPeer, volts: list[float], z: list[float]) -> float:
    step = peer.step
    t0 = time.perf_counter()
    for v, zk in zip(volts, z, strict=True):
        step(v, zk)
    return (time.perf_counter() - t0) / len(z) * 1e6


def _p99_per_step(est: estimation.Estimator, volts: list[float], z: list[float]) -> float:
    clock = time.perf_counter_ns
    times = []
    for v, zk in zip(volts, z, strict=True):
        t0 = clock()
        est.predict(v)
        est.update(zk)
        times.append(clock() - t0)
    return float(np.percentile(times, 99)) / 1e3


def _time_halves(est: estimation.Estimator, volts: list[float], z: list[float],
                 driven: bool) -> tuple[float, float]:
    """Median ns per sample of the correction and of the prediction, each timed alone, through
    :class:`sma_hil.estimation.Driver` or, ``driven`` false, its peer: the same calls inline."""
    clock = time.perf_counter_ns
    drive = estimation.Driver(est)
    correct, predict = drive.correct, drive.predict
    update, step = est.update, est.predict
    corrections, predictions = [], []
    for k, (v, zk) in enumerate(zip(volts, z, strict=True), 1):
        t0 = clock()
        if driven:
            predict(v)
        else:
            step(v)
        t1 = clock()
        if driven:
            correct(k, zk)
        else:
            update(zk)
        t2 = clock()
        predictions.append(t1 - t0)
        corrections.append(t2 - t1)
    return statistics.median(corrections), statistics.median(predictions)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=3000, help="samples per timed batch")
    ap.add_argument("--repeats", type=int, default=7, help="alternating batches per filter")
    args = ap.parse_args()
    cfg = config.Config()
    dt = 1.0 / cfg.loop.rate_Hz
    truth = estimation.simulate_truth(cfg, profiles.voltage_profile(cfg.loop.profile),
                               cfg.loop.duration_s, dt)
    volts_all, z_all = truth.volts.tolist(), truth.z_rad.tolist()
    n = len(z_all) - 1
    print(f"default run: {cfg.loop.profile}, {cfg.loop.duration_s:g} s at "
          f"{cfg.loop.rate_Hz:g} Hz, quantised angle; {args.repeats} alternating batches of "
          f"{args.samples} steps per filter")
    peers: dict[str, type[PaperPeer] | type[CoupledPeer]] = {"paper": PaperPeer,
                                                             "coupled": CoupledPeer}
    targets = {"paper": 0.5, "coupled": 3.0}
    for kind in ("paper", "coupled"):
        times: dict[str, list[float]] = {"compiled": [], "python": [], "filterpy": []}
        gated = 0
        for r in range(args.repeats):
            start = (r * args.samples) % max(1, n - args.samples)
            volts = volts_all[start:start + args.samples]
            z = z_all[start + 1:start + 1 + args.samples]
            ests = {b: estimation.make_estimator(cfg, dt, kind, backend=b)
                    for b in ("compiled", "python")}
            peer = peers[kind](cfg, dt)
            for est in ests.values():
                _to_batch_start(est, None, volts_all[:start], z_all[1:start + 1])
            for v, zk in zip(volts_all[:start], z_all[1:start + 1], strict=True):
                peer.step(v, zk)
            before = ests["compiled"].rejected
            times["compiled"].append(_time_ours(ests["compiled"], volts, z))
            gated += ests["compiled"].rejected - before
            times["python"].append(_time_ours(ests["python"], volts, z))
            times["filterpy"].append(_time_peer(peer, volts, z))
        med = {k: statistics.median(v) for k, v in times.items()}
        p99 = {b: _p99_per_step(estimation.make_estimator(cfg, dt, kind, backend=b),
                                volts_all[:n], z_all[1:]) for b in ("compiled", "python")}
        print(f"{kind:8s} compiled {med['compiled']:6.2f} us/step (target <= "
              f"{targets[kind]:g})  python {med['python']:6.2f}  filterpy "
              f"{med['filterpy']:6.2f}  ratios: filterpy/compiled "
              f"{med['filterpy'] / med['compiled']:5.1f}x, python/compiled "
              f"{med['python'] / med['compiled']:5.1f}x; p99 compiled {p99['compiled']:5.1f} us, "
              f"python {p99['python']:5.1f} us (budget 50 us); gated in the timed batches: "
              f"{gated}")
    p = model.Params.from_config(cfg)
    plant_us = {}
    for b in ("compiled", "python"):
        runs_us = []
        for _ in range(args.repeats):
            plant = make_plant(p, backend=b)
            t0 = time.perf_counter()
            for v in volts_all[:args.samples]:
                plant.step(v, dt)
            runs_us.append((time.perf_counter() - t0) / args.samples * 1e6)
        plant_us[b] = statistics.median(runs_us)
    print(f"plant step ({model.substeps_for(p, dt)} substeps): compiled "
          f"{plant_us['compiled']:.2f} us (target <= 1), python {plant_us['python']:.2f} us, "
          f"ratio {plant_us['python'] / plant_us['compiled']:.1f}x")
    for kind in ("paper", "coupled"):
        rates = {}
        for b in ("compiled", "python"):
            est = estimation.make_estimator(cfg, dt, kind, backend=b)
            t0 = time.perf_counter()
            estimation.run_estimator(est, truth.volts, truth.z_rad)
            rates[b] = len(z_all) / (time.perf_counter() - t0)
        print(f"offline replay ({kind}, estimation.run_estimator with snapshots): compiled "
              f"{rates['compiled']:,.0f} steps/s ({rates['compiled'] * dt:,.0f}x real time; "
              f"target >= 300x), python {rates['python']:,.0f} steps/s "
              f"({rates['python'] * dt:,.0f}x), ratio {rates['compiled'] / rates['python']:.1f}x")
    scenario = offline.Scenario(cfg=cfg, duration_s=20.0, controller="pid",
                                reference="step:theta=0.3,t=1")
    speed = {}
    for b in ("compiled", "python"):
        kernel.use(b)
        runs_s = []
        for _ in range(3 if b == "compiled" else 1):
            t0 = time.perf_counter()
            offline.run(scenario)
            runs_s.append(time.perf_counter() - t0)
        speed[b] = scenario.duration_s / statistics.median(runs_s)
    kernel.use(None)
    print(f"offline scenario (plant + coupled filter + PID, 20 s, offline.run): compiled "
          f"{speed['compiled']:,.0f}x real time (target >= 500x), python "
          f"{speed['python']:,.0f}x, ratio {speed['compiled'] / speed['python']:.1f}x")
    for kind in ("paper", "coupled"):
        runs: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
        for r in range(args.repeats):
            start = (r * args.samples) % max(1, n - args.samples)
            volts = volts_all[start:start + args.samples]
            z = z_all[start + 1:start + 1 + args.samples]
            for driven in (False, True) if r % 2 == 0 else (True, False):
                est = estimation.make_estimator(cfg, dt, kind)
                _to_batch_start(est, None, volts_all[:start], z_all[1:start + 1])
                runs[driven].append(_time_halves(est, volts, z, driven))
        (c_in, p_in), (c_dr, p_dr) = ((statistics.median(t[0] for t in runs[d]),
                                       statistics.median(t[1] for t in runs[d]))
                                      for d in (False, True))
        print(f"ekf.Driver ({kind}): correction {c_dr / 1e3:.3f} us against {c_in / 1e3:.3f} us "
              f"inline, ratio {c_dr / c_in:.2f} ({c_dr - c_in:+.0f} ns); prediction "
              f"{p_dr / 1e3:.2f} us against {p_in / 1e3:.2f} us, ratio {p_dr / p_in:.2f} "
              "(per-sample medians, each half timed alone)")


if __name__ == "__main__":
    main()
