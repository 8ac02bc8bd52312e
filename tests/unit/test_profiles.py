"""Voltage and reference profiles: values, and one-line errors for bad specifications."""

from __future__ import annotations

import math

import pytest

from sma_hil.control.profiles import ProfileError, reference_profile, voltage_profile


def test_constant_and_switching_step():
    assert voltage_profile("constant:volts=7")(123.0) == 7.0
    v = voltage_profile("switching-step:high=9,low=5,t_high=2,t_low=4")
    assert [v(t) for t in (0.0, 1.99, 2.0, 3.99, 4.0, 100.0)] == [9, 9, 5, 5, 0, 0]
    default = voltage_profile("switching-step")
    assert default(0.0) > default(15.0) > default(25.0) == 0.0


def test_sinusoid_heats_on_both_signs():
    v = voltage_profile("sinusoid:amplitude=10,omega=0.5")
    quarter = math.pi / 0.5 / 2
    assert v(quarter) == pytest.approx(10.0)
    assert v(3 * quarter) == pytest.approx(10.0)
    assert all(v(t / 10) >= 0 for t in range(200))


def test_csv_profiles(tmp_path):
    path = tmp_path / "v.csv"
    path.write_text("t_s,voltage_V\n0,0\n1,10\n2,4\n")
    v = voltage_profile(f"csv:path={path}")
    assert [v(t) for t in (0.0, 0.5, 1.0, 1.5, 2.0)] == pytest.approx([0, 5, 10, 7, 4])
    assert v(-1.0) == 0.0 and v(2.5) == 0.0
    ref_path = tmp_path / "r.csv"
    ref_path.write_text("t_s,theta_rad\n1,0.1\n3,0.3\n")
    r = reference_profile(f"csv:path={ref_path}", theta0_rad=-0.7)
    assert [r(0.0), r(2.0), r(9.0)] == pytest.approx([0.1, 0.2, 0.3])


def test_references():
    step = reference_profile("step:theta=0.2,t=1", theta0_rad=-0.785)
    assert step(0.5) == -0.785 and step(1.0) == 0.2
    assert reference_profile("sinusoid:amplitude=0.1,omega=1,offset=-0.3", 0.0)(0.0) == -0.3


@pytest.mark.parametrize("spec", [
    "", "bogus", "constant", "constant:volts=x", "constant:volts=7,amps=2", "constant:volts",
    "switching-step:t_high=5,t_low=1", "sinusoid:amplitude=inf", "csv:path=/no/such.csv",
    "constant:volts=1,volts=2",
])
def test_bad_voltage_specs(spec):
    with pytest.raises(ProfileError) as info:
        voltage_profile(spec)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("content", ["", "a,b\n1,2\n", "t_s,voltage_V\n1,x\n",
                                     "t_s,voltage_V\n1,1\n0,2\n"])
def test_bad_csv_files(tmp_path, content):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(ProfileError):
        voltage_profile(f"csv:path={path}")


@pytest.mark.parametrize("spec", ["step", "step:theta=a", "ramp:theta=1", "sinusoid:omega=1"])
def test_bad_reference_specs(spec):
    with pytest.raises(ProfileError):
        reference_profile(spec, 0.0)
