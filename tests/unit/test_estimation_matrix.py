"""The estimation matrix's claims, fast: every input of the shipped study file
(studies/estimation.toml), each with an exact-model cell, a mis-set convection coefficient and
a warmer room, from a right and two wrong initial temperatures, one seed, both filters, the
shipped defaults (the full matrix, 20 seeds a cell: tools/check/estimation_matrix.py)."""

from __future__ import annotations

import tomllib

import pytest
from support import REPO

from sma_hil import config
from sma_hil.runtime import offline

STUDY_FILE = REPO / "studies" / "estimation.toml"
STUDY = tomllib.loads(STUDY_FILE.read_text(encoding="utf-8"))
CELLS = (("exact", 0.0), ("h0 x0.8", 15.0), ("T_inf +3", -10.0))


def _spec(name: str) -> tuple[dict, float]:
    spec = dict(STUDY["inputs"][name])
    for key in ("profile", "reference"):
        if spec.get(key, "").startswith("csv:path="):
            spec[key] = f"csv:path={STUDY_FILE.parent / spec[key][len('csv:path='):]}"
    return spec, float(spec.pop("duration_s"))


@pytest.mark.parametrize("name", list(STUDY["inputs"]))
def test_the_coupled_filter_meets_its_temperature_claims_on_every_input(name):
    spec, duration = _spec(name)
    base = config.Config()
    for truth, error in CELLS:
        cfg = base.replace(estimator={"x0_error_temp_C": error})
        changes = STUDY["truths"][truth]
        truth_cfg = base.replace(**changes) if changes else None
        results = {kind: offline.run(offline.Scenario(cfg=cfg, duration_s=duration,
                                                        truth_cfg=truth_cfg, estimator=kind,
                                                        seed=3, **spec))
                   for kind in ("paper", "coupled")}
        coupled = results["coupled"]
        assert coupled.trip is None, (name, truth, error, coupled.trip)
        assert coupled.accepted.all() and coupled.catch_ups == 0, (name, truth, error)
        paper_T, coupled_T = results["paper"].rms()[3], coupled.rms()[3]
        if truth == "exact" and error == 0.0:
            assert coupled_T <= paper_T + 0.5, (name, coupled_T, paper_T)
        else:
            assert coupled_T <= paper_T / 3, (name, truth, error, coupled_T, paper_T)
        # stress and angle: the coupled filter's model beats the paper's differences
        assert coupled.rms()[2] < results["paper"].rms()[2] / 10, (name, truth, error)
        assert coupled.rms()[0] < results["paper"].rms()[0], (name, truth, error)


@pytest.mark.parametrize("seed,error", [(19, 0.0), (4, -10.0)])
def test_a_wire_that_settles_at_the_end_of_its_transformation(seed, error):
    """Constant 7 V in a room 3 degC warmer than configured: the wire settles where its
    transformation ends (xi creeps to 0 over the last tens of seconds, a count at a time).
    With these seeds' encoder zeros an estimate that finished transforming a little early once
    kept an offset of xi it could no longer shed and ran its temperature away by 20 degC
    (docs/MODEL.md). The claim holds here too, and the estimate ends within a degree of the
    truth."""
    spec, duration = _spec("constant-7V")
    base = config.Config()
    cfg = base.replace(estimator={"x0_error_temp_C": error})
    truth_cfg = base.replace(**STUDY["truths"]["T_inf +3"])
    results = {kind: offline.run(offline.Scenario(cfg=cfg, duration_s=duration,
                                                    truth_cfg=truth_cfg, estimator=kind,
                                                    seed=seed, **spec))
               for kind in ("paper", "coupled")}
    coupled = results["coupled"]
    assert coupled.truth[-1, 3] > coupled.truth[int(20.0 / 0.001), 3] + 1.0, "still heating"
    assert coupled.rms()[3] <= results["paper"].rms()[3] / 3
    assert abs(coupled.estimate[-1, 3] - coupled.truth[-1, 3]) < 1.0
