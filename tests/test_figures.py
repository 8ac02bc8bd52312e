"""The review's figures (sma_hil.log.figures): exact sums whatever the order and grouping,
the configuration's gate, and the same figures fed batch by batch as fed at once."""

from __future__ import annotations

import math

import numpy as np

from sma_hil import config
from sma_hil.log.figures import ExactSum, Figures, gate_of

CFG = config.Config()
CONFIG_TOML = config.dumps(CFG)


# -- the exact sum ---------------------------------------------------------------------------

def test_exact_sum_is_the_correctly_rounded_sum_in_any_order_and_grouping():
    rng = np.random.default_rng(11)
    values = np.concatenate([
        rng.normal(size=3000) * 10.0 ** rng.integers(-30, 30, 3000),
        [5e-324, -5e-324, 2.5e-308, 1.7976931348623157e308, -1.7976931348623157e308, 0.0,
         -0.0, 1e16, 1.0, -1e16],
        rng.chisquare(1, 2000)])
    expected = math.fsum(values.tolist())           # Shewchuk: correctly rounded
    assert expected != float(np.sum(values))        # the plain float sum is not
    for seed in range(4):
        shuffled = np.random.default_rng(seed).permutation(values)
        s = ExactSum()
        for part in np.array_split(shuffled, 1 + 7 * seed):
            s.add(part)
        assert s.value() == expected


def test_exact_sum_of_non_finite_values_is_what_floating_point_gives():
    for values, expected in (([1.0, math.inf, 2.0], math.inf), ([-math.inf, 1.0], -math.inf),
                             ([math.inf, -math.inf], math.nan), ([math.nan, 1.0], math.nan),
                             ([1e308, 1e308], math.inf), ([], 0.0)):
        s = ExactSum()
        s.add(np.array(values[::-1]))
        got = s.value()
        assert got == expected or (math.isnan(expected) and math.isnan(got)), values


def test_gate_comes_from_the_configuration_or_the_default():
    assert gate_of(CONFIG_TOML) == CFG.estimator.gate_chi2
    assert gate_of('[estimator]\ngate_chi2 = 9.5\n') == 9.5
    for text in ("", "not toml [", "estimator = 3", '[estimator]\ngate_chi2 = "x"'):
        assert gate_of(text) == 25.0, text


def test_figures_fed_in_batches_equal_figures_fed_at_once():
    """The join keeps only what can still pair; fed 1 to 5000 messages a batch (a bound on
    what it keeps that no truth comes too late for), it gives the figures of the whole."""
    rng = np.random.default_rng(6)
    n = 20000
    seq = np.arange(n) + 7
    est = rng.normal(size=(n, 4))
    truth_seq = np.sort(rng.choice(np.arange(-50, n + 50), n - 2000, replace=False))
    truth_seq = np.sort(np.concatenate([truth_seq, truth_seq[::97]]))  # repeats: first counts
    truth = rng.normal(size=(len(truth_seq), 4))
    nis = rng.chisquare(1, n) * 2
    ref = np.where(rng.random(n) < 0.5, np.nan, rng.normal(size=n))

    def fed(size: int | None, pending: int | None) -> dict | None:
        f = Figures(version="v", bus="b", gate=5.0, can_frames=True, pending=pending)
        step = size or n
        for a in range(0, n, step):
            b = a + step
            f.encoder(seq[a:b], est[a:b, 0] + 0.01)
            f.ekf(seq[a:b], est[a:b], nis[a:b])
            f.command(seq[a:b], ref[a:b])
            t = (truth_seq >= (seq[a] if a else -10**9)) & \
                (truth_seq < (seq[b] if b < n else 10**9))
            f.truth(truth_seq[t], truth[t])
            f.span(a, min(b, n))
        return f.summary()

    whole = fed(None, None)
    for size in (1, 37, 5000):
        assert fed(size, 12000) == whole, size
    assert whole["tracking"] is not None and whole["rms_error"]["temp_C"] is not None
