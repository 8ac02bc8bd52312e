"""``sma-hil simulate``: the model alone, offline, written as CSV."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from sma_hil import config
from sma_hil.control import profiles
from sma_hil.plant import model


def test_simulate_csv_matches_the_model(cli, tmp_path):
    out = tmp_path / "sim.csv"
    res = cli("simulate", "--profile", "constant:volts=7", "--duration", "2", "--dt", "0.01",
              "--out", str(out))
    assert res.returncode == 0, res.stderr
    with out.open() as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == model.SIM_COLUMNS
    data = np.array(rows[1:], dtype=float)
    assert data.shape == (201, len(model.SIM_COLUMNS))
    expected = model.simulate(model.Params.from_config(config.Config()),
                              profiles.voltage_profile("constant:volts=7"), 2.0, 0.01)
    assert data == pytest.approx(expected, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("args", [
    ["--profile", "nonsense"], ["--duration", "-1"], ["--dt", "zero"], ["--bogus"],
    ["--out", "/nonexistent-dir/x.csv", "--duration", "0.01"], ["--out", "x.txt"],
])
def test_simulate_bad_input_exit_2(cli, args):
    res = cli("simulate", *args)
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "Traceback" not in res.stderr
