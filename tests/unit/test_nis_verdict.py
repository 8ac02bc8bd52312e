"""The review's NIS verdict against chi-square samples drawn independently: a mean of N
chi-square(1) draws is judged consistent about 95 % of the time, the same draws scaled down
(a filter whose variance is too large) conservative and scaled up overconfident."""

from __future__ import annotations

import numpy as np
import pytest

from sma_hil.log.review import nis_verdict


@pytest.mark.parametrize("n", [10, 300, 30_000])
def test_a_consistent_filters_mean_nis_is_judged_consistent_95_percent_of_the_time(n):
    rng = np.random.default_rng(n)
    means = rng.chisquare(1, size=(400, n)).mean(axis=1)
    share = np.mean([nis_verdict(float(m), n).startswith("consistent") for m in means])
    assert 0.91 <= share <= 0.99, share        # 95 %, within the binomial spread of 400


@pytest.mark.parametrize("n", [300, 30_000])
@pytest.mark.parametrize("scale,word", [(0.5, "conservative"), (2.0, "overconfident")])
def test_a_filter_off_by_a_factor_of_two_is_judged_so(n, scale, word):
    rng = np.random.default_rng(7)
    for m in scale * rng.chisquare(1, size=(20, n)).mean(axis=1):
        verdict = nis_verdict(float(m), n)
        assert verdict.startswith(word), verdict
        assert f"for {n} samples" in verdict


def test_no_samples_no_verdict():
    assert nis_verdict(None, 0) == "no samples to judge"
