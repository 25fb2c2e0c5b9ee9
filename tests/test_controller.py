"""The grip regulator and its advisor."""

import math

import numpy as np
import pytest

from instrument.controller import advise_gains, loop_margins, pid_step
from instrument.device import Drive
from instrument.equilibrium import equilibrium_for_torque
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt
from instrument.simulator import SimulatedGripper


def test_pid_integrates_the_error():
    tau, integ, _, sat = pid_step(-1e-4, 0.0, -1e-9, 0.0, 0.0, 2e-5, 0.0, 0.0, 0.0, 1e-4, -1e-7)
    assert sat == 0
    assert integ == pytest.approx(-1e-9 + 2e-5 * -1e-4 * 1e-4)
    assert tau == -1e-9  # output before this sample's integration


def test_pid_output_is_one_sided_and_does_not_wind_up():
    # Saturated at tau_min with the error pushing further: the integrator holds.
    tau, integ, _, sat = pid_step(-1.0, 0.0, -2e-7, 0.0, 0.0, 2e-5, 0.0, 0.0, 0.0, 1e-4, -1e-7)
    assert tau == -1e-7 and sat == -1 and integ == -2e-7
    # At zero torque with a positive error (wants to push jaw 2 open): no torque, no windup.
    tau, integ, _, sat = pid_step(1e-3, 0.0, 0.0, 0.0, 0.0, 2e-5, 0.0, 0.0, 0.0, 1e-4, -1e-7)
    assert tau == 0.0 and sat == 1 and integ == 0.0


def test_integral_gain_of_model_md_has_gain_margin_about_three():
    margins = [loop_margins(2e-5, 0.0, 0.0, k)[0] for k in np.geomspace(1e-3, 1.0, 5)]
    # MODEL.md: "gain margin about 3"; with the loop's 1.5-sample delay it comes out near 4.
    assert 2.5 < min(margins) < 4.5


def test_advisor_meets_its_target_gain_margin_over_the_range():
    advice = advise_gains(target_gain_margin=4.0)
    assert advice.gain_margin == pytest.approx(4.0, rel=1e-6)
    assert advice.phase_margin > math.radians(45)
    assert 1e-6 < advice.settings.ki < 1e-4
    assert advice.step_theta4[-1] == pytest.approx(1.0, abs=0.05)  # integral action: no offset


def test_proportional_action_is_destabilising_for_soft_samples():
    gm_i = loop_margins(2e-5, 0.0, 0.0, 1e-3)[0]
    gm_pi = loop_margins(2e-5, 2e-6, 0.0, 1e-3)[0]
    assert gm_pi < 1.0 < gm_i


@pytest.mark.parametrize("k", [1e-3, 1e-2, 1e-1, 1.0])
def test_advised_pid_holds_the_grip_without_oscillation(k):
    sample = KelvinVoigt(k, 1e-2)
    target = equilibrium_for_torque(DEFAULT_GRIPPER, sample, -2e-9).theta4
    sim = SimulatedGripper(sample, noise=None)
    sim.configure(advise_gains().settings)
    sim.drive(Drive("torque", offset=-1.5e-9, ramp=0.5))
    sim.read(10_000)
    sim.drive(Drive("regulate", offset=target))
    sim.read(150_000)
    tail = sim.read(10_000)
    err = tail.theta4 - target
    # Converged to within 1 % (soft, viscous samples leave a slow tail: the closed loop has a
    # pole near the plant's zero at about -k/c), and no oscillation: the error decays
    # monotonically without changing sign. Below 1e-15 rad (a stiff sample's loop converges to
    # ~5e-17 rad, a few tens of ulps of theta4) the error is the loop's round-off: its sign is
    # no oscillation.
    assert np.max(np.abs(err)) < 1e-2 * abs(target)
    moving = err[np.abs(err) > 1e-15]
    assert np.all(np.sign(moving) == np.sign(moving[:1]))
    assert np.all(np.diff(np.abs(err)) <= 1e-15)


def test_predicted_step_starts_at_zero_and_settles_without_offset():
    from instrument.controller import predicted_step

    t, y = predicted_step(2e-5, 1e-2)
    assert t[0] == 0.0 and abs(y[0]) < 1e-12
    assert np.all(np.diff(t) > 0)
    assert y[-1] == pytest.approx(1.0, abs=0.02)
    assert np.max(y) < 1.1  # no large overshoot


def test_advise_command_prints_the_margins_and_plots(tmp_path, capsys):
    from server.cli import main

    png = tmp_path / "step.png"
    assert main(["advise", "--gain-margin", "3", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "proposed integral gain" in out
    margins = [float(line.split()[1]) for line in out.splitlines()[2:7]]
    assert min(margins) == pytest.approx(3.0, abs=0.05)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["advise", "--k-min", "1", "--k-max", "0.1"]) == 2


def test_advice_leaves_the_step_prediction_until_asked(monkeypatch):
    # The measurement only needs the gain: the step response (hundreds of matrix exponentials)
    # is computed on first access, once, and the advice itself is cached per arguments.
    import instrument.controller as controller

    calls = []
    real = controller.predicted_step

    def counting(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(controller, "predicted_step", counting)
    advice = advise_gains(target_gain_margin=3.5, k_range=(2e-3, 0.5))
    assert calls == []
    assert advise_gains(target_gain_margin=3.5, k_range=(2e-3, 0.5)) is advice
    assert advice.step_theta4[-1] == pytest.approx(1.0, abs=0.05)
    assert advice.step_time.shape == advice.step_theta4.shape
    assert len(calls) == 1
    assert calls[0][1] == 2e-3  # at the softest sample of the range


@pytest.mark.parametrize("k", [1e-3, 1.0])
def test_predicted_step_matches_the_matrix_exponential(k, monkeypatch):
    import instrument.controller as controller

    ki = advise_gains().settings.ki
    t, fast = controller.predicted_step(ki, k)
    monkeypatch.setattr(controller, "EIG_COND_MAX", 0.0)  # force the expm path
    t_ref, ref = controller.predicted_step(ki, k)
    np.testing.assert_array_equal(t, t_ref)
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-7)
    assert ref[0] == pytest.approx(0.0, abs=1e-12) and ref[-1] == pytest.approx(1.0, abs=0.05)
