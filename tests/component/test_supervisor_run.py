"""The safety supervisor in real lockstep runs (the embedded emulated rig on python-can's
virtual bus): what a controller's nonsense becomes in the log and on the wire, and the
over-temperature trip on the estimate when the heat bound cannot see the heat."""

from __future__ import annotations

import io
import math

import pytest
from support.harness import assert_safe, events_of, wire_commands
from support.logs import read_topics

from sma_hil import config
from sma_hil.control import Controller
from sma_hil.control.safety import HeatBound
from sma_hil.plant import model
from sma_hil.runtime import session

CFG = config.Config()
V_MAX = CFG.safety.V_max_V
DT = 1.0 / CFG.loop.rate_Hz
#: one duty step of the DBC's PWM_CMD (16 bits over [0, 1]): a clamped V_max may round by half
DUTY_LSB = 1.0 / 65535


class Scripted(Controller):
    """Outputs ``outputs[k % len]`` at sample k, whatever the estimate."""

    name = "scripted"

    def __init__(self, outputs: list[float]) -> None:
        self.outputs = outputs

    def output(self, t_s: float, theta_rad: float, omega_rad_s: float) -> float:
        return self.outputs[round(t_s / DT) % len(self.outputs)]


def expected_volts(request: float) -> float:
    """What the documented clamp makes of a request: non-finite or non-positive 0 V, above
    V_max (+inf too) V_max, else the request."""
    if not request > 0.0:
        return 0.0
    return min(request, V_MAX)


def lockstep_run(tmp_path, controller: Controller, cfg: config.Config = CFG,
                 rig_cfg: config.Config | None = None, duration_s: float = 0.3,
                 **options) -> tuple[session.RunOutcome, dict]:
    opts = session.RunOptions(log=str(tmp_path / "run.mcap"), lockstep=True,
                              duration_s=duration_s, **options)
    with session.Run(cfg, opts, controller=controller, rig_cfg=rig_cfg,
                     out=io.StringIO()) as run:
        outcome = run.execute()
    return outcome, read_topics(outcome.log_path)


NONSENSE = {
    "nan": [math.nan], "+inf": [math.inf], "-inf": [-math.inf], "negative": [-3.0],
    "above V_max": [V_MAX * 1.7], "huge": [1e300],
    "mixed": [math.nan, 4.0, math.inf, -math.inf, -0.5, V_MAX + 1.0, 0.0, V_MAX, 7.25],
}


@pytest.mark.parametrize("name", list(NONSENSE))
def test_nonsense_from_a_controller_is_sent_and_logged_as_zero_or_v_max(tmp_path, name):
    """Each sample's command, in /rig/command and on the wire (PWM_CMD decoded from the
    DBC), is exactly the clamp of what the controller asked for; the commands above V_max
    (and only those) are counted in the log."""
    outputs = NONSENSE[name]
    outcome, topics = lockstep_run(tmp_path, Scripted(outputs))
    assert outcome.exit_code == 0, outcome
    commands = [m for m in topics["/rig/command"] if m["seq"] >= 0]
    steps = round(0.3 / DT)
    assert len(commands) >= steps
    wire = {c["answers_seq"]: c for c in wire_commands(topics) if c["enable"]}
    for m in commands[:-1]:
        want = expected_volts(outputs[m["seq"] % len(outputs)])
        assert m["voltage_V"] == want, (m, want)
        duty = wire[m["seq"]]["duty"]
        if want == 0.0:
            assert duty == 0.0, m
        else:
            assert duty == pytest.approx((want / CFG.pwm.V_supply_V) ** 2, abs=DUTY_LSB / 2)
    clamped = sum(1 for m in commands[:-1] if outputs[m["seq"] % len(outputs)] > V_MAX)
    counted = events_of(topics, "commands_clamped")
    if clamped:
        assert len(counted) == 1 and counted[0]["message"].startswith(f"{clamped} ")
    else:
        assert not counted
    assert_safe(topics)


def _worse_cooled(cfg: config.Config) -> config.Config:
    """The rig's wire convects half the heat the host's model says (a wire in still air
    where the model assumed a draught): the heat bound, driven by the model, reads low."""
    return cfg.replace(heat={"h0_W_per_m2_C": cfg.heat.h0_W_per_m2_C / 2})


@pytest.mark.parametrize("t_max", [60.0, 80.0])
@pytest.mark.parametrize("bound", ["absent", "below the limit"])
def test_the_estimate_trips_over_temperature_on_its_own(tmp_path, t_max, bound):
    """Heated at 9 V past T_max: with the heat bound switched off (the shipped rig), and with
    it on but reading low (a worse-cooled rig, the bound still below T_max when the estimate
    trips), the estimate trips, within 0.1 s of rig time of the truth crossing T_max (the
    coupled filter learns the rig's convection as it goes), and the commands are 0 V from
    then on."""
    cfg = CFG.replace(safety={"T_max_C": t_max, "heat_balance_check": bound != "absent"})
    rig = CFG if bound == "absent" else _worse_cooled(CFG)
    outcome, topics = lockstep_run(tmp_path, Scripted([9.0]), cfg, rig_cfg=rig,
                                   duration_s=8.0)
    assert outcome.trip == "over_temperature", (outcome.trip, outcome.trip_detail)
    assert outcome.trip_detail.startswith("estimated wire temperature"), outcome.trip_detail
    assert outcome.exit_code == session.EXIT_TRIPPED
    crossed = next(m["seq"] for m in topics["/plant/truth"] if m["temp_C"] > t_max)
    est = {m["seq"]: m["temp_C"] for m in topics["/ekf/state"]}
    tripped = next(s for s in sorted(est) if est[s] > t_max)
    assert abs(tripped - crossed) * DT <= 0.1, (tripped, crossed)
    if bound != "absent":
        heat = HeatBound(model.Params.from_config(cfg), DT)
        for m in topics["/rig/command"]:
            if 0 <= m["seq"] < tripped:
                heat.advance(m["voltage_V"])
        assert heat.temp_C < t_max - 1.0, "the heat bound was not below the limit"
    after = [m["voltage_V"] for m in topics["/rig/command"] if m["seq"] >= tripped]
    assert after and all(v == 0.0 for v in after)
    assert_safe(topics)
