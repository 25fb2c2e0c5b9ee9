"""Nonlinear equations of motion (Eqs. 14-15): equilibrium, energy, steady state independent of c."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from instrument.dynamics import energy, nonlinear_system, plant_vector, rhs
from instrument.equilibrium import equilibrium_for_torque
from instrument.params import GripperParams, KelvinVoigt

G = GripperParams()
ZERO = np.zeros(2)


def _grad(fun, x, steps):
    out = np.empty_like(x)
    for i, h in enumerate(steps):
        dx = np.zeros_like(x)
        dx[i] = h
        out[i] = (fun(x + dx) - fun(x - dx)) / (2 * h)
    return out


def test_rest_is_an_equilibrium_without_torque():
    p = plant_vector(G, KelvinVoigt(1e-2, 1e-3))
    np.testing.assert_array_equal(rhs(0.0, np.zeros(4), ZERO, p), np.zeros(4))


def test_grip_point_is_an_equilibrium():
    s = KelvinVoigt(1e-2, 1e-3)
    op = equilibrium_for_torque(G, s, -2e-9)
    x = np.array([op.theta2, 0.0, op.theta4, 0.0])
    dx = rhs(0.0, x, np.array([op.tau2, 0.0]), plant_vector(G, s))
    scale = 2e-9 / G.inertia  # angular acceleration of the grip torque alone
    assert np.max(np.abs(dx)) < 1e-12 * scale


def test_torque_on_jaw_2_closes_it():
    p = plant_vector(G, KelvinVoigt(1e-2, 1e-3))
    dx = rhs(0.0, np.zeros(4), np.array([-2e-9, 0.0]), p)
    assert dx[1] < 0 and dx[3] == 0.0


@pytest.mark.parametrize("k", [1e-3, 1e-2, 1.0])
def test_energy_is_conserved_by_the_undamped_equations(k):
    g = GripperParams(damping=0.0)
    p = plant_vector(g, KelvinVoigt(k, 0.0))
    rng = np.random.default_rng(int(k * 1000))
    steps = [1e-7, 1e-3, 1e-7, 1e-3]
    for _ in range(10):
        x = np.array([rng.uniform(-1e-2, 0), rng.uniform(-5, 5), rng.uniform(-1e-3, 1e-3),
                      rng.uniform(-5, 5)])
        grad = _grad(lambda y: energy(y, p), x, steps)
        f = rhs(0.0, x, ZERO, p)
        terms = grad * f
        # dE/dt = grad E . f vanishes: the terms cancel to round-off of their size.
        assert abs(terms.sum()) < 1e-6 * np.abs(terms).max()


def test_energy_is_conserved_along_an_undamped_trajectory():
    p = plant_vector(GripperParams(damping=0.0), KelvinVoigt(1e-2, 0.0))
    x0 = np.array([-5e-3, 1.0, -1e-3, -2.0])
    sol = solve_ivp(lambda t, x: rhs(t, x, ZERO, p), (0.0, 5e-3), x0, method="DOP853",
                    rtol=1e-11, atol=1e-15)
    e = np.array([energy(x, p) for x in sol.y.T])
    assert sol.success and len(e) > 20
    assert np.max(np.abs(e - e[0])) < 1e-8 * e[0]
    # ... and is dissipated once the dampers are back.
    p_damped = plant_vector(G, KelvinVoigt(1e-2, 1e-3))
    sol = solve_ivp(lambda t, x: rhs(t, x, ZERO, p_damped), (0.0, 5e-3), x0, method="LSODA",
                    rtol=1e-9, atol=1e-15)
    assert energy(sol.y[:, -1], p_damped) < 0.9 * energy(x0, p_damped)


def test_steady_state_does_not_depend_on_c():
    """A step of grip torque, integrated to rest, lands on the same point for any c."""
    tau = np.array([-2e-9, 0.0])
    ends = []
    for c in (1e-4, 1e-3):
        s = KelvinVoigt(1e-2, c)
        p = plant_vector(G, s)
        sol = solve_ivp(lambda t, x, p=p: rhs(t, x, tau, p), (0.0, 0.6), np.zeros(4),
                        method="LSODA", rtol=1e-8, atol=1e-14)
        assert sol.success
        ends.append(sol.y[:, -1])
    op = equilibrium_for_torque(G, KelvinVoigt(1e-2, 0.0), -2e-9)
    for end in ends:
        assert end[0] == pytest.approx(op.theta2, rel=1e-6)
        assert end[2] == pytest.approx(op.theta4, rel=1e-6)
        assert abs(end[1]) < 1e-8 and abs(end[3]) < 1e-8
    assert ends[0][2] == pytest.approx(ends[1][2], rel=1e-6)


def test_python_control_system_uses_the_same_rhs():
    s = KelvinVoigt(1e-2, 1e-3)
    sys = nonlinear_system(G, s)
    x = np.array([-1e-3, 0.2, -1e-4, -0.1])
    u = np.array([-1e-9, 0.0])
    np.testing.assert_array_equal(sys.dynamics(0.0, x, u), rhs(0.0, x, u, plant_vector(G, s)))
    np.testing.assert_array_equal(sys.output(0.0, x, u), [x[0], x[2]])


def test_arms_only_dissipate_power_balance():
    """With undamped jaws and no input, dE/dt = -c du/dt^2 - sum_i f_i^2 / c_i (each arm's
    dashpot dissipates; its spring stores f_i^2 / (2 k_i))."""
    from instrument.dynamics import P_ARMS, n_states
    from instrument.samples import GeneralizedMaxwell

    g = GripperParams(damping=0.0)
    sample = GeneralizedMaxwell(k_inf=0.01, c=1e-3, arms=[(0.02, 2e-4), (0.005, 5e-2)])
    p = plant_vector(g, sample)
    assert n_states(p) == 6
    rng = np.random.default_rng(3)
    steps = [1e-7, 1e-3, 1e-7, 1e-3, 1e-10, 1e-10]
    for _ in range(10):
        x = np.array([rng.uniform(-1e-2, 0), rng.uniform(-5, 5), rng.uniform(-1e-3, 1e-3),
                      rng.uniform(-5, 5), rng.uniform(-1e-7, 1e-7), rng.uniform(-1e-7, 1e-7)])
        f = rhs(0.0, x, ZERO, p)
        de_dt = _grad(lambda y: energy(y, p), x, steps) @ f
        l = G.jaw_length
        from instrument.kinematics import closure

        _, th3 = closure(G.theta2_hat + x[0], G.theta4_hat + x[2], G.frame_length, l)
        udot = x[1] * l * np.sin(G.theta2_hat + x[0] - th3) - x[3] * l * np.sin(
            G.theta4_hat + x[2] - th3)
        rates = p[P_ARMS + 1::2]  # k_i / c_i
        ks = p[P_ARMS::2]
        dissipated = 1e-3 * udot**2 + np.sum(x[4:] ** 2 * rates / ks)
        assert de_dt == pytest.approx(-dissipated, rel=1e-5)


def test_kelvin_voigt_models_give_the_same_parameter_vector():
    from instrument.samples import GeneralizedMaxwell
    from instrument.samples import KelvinVoigt as ModelKelvinVoigt

    p = plant_vector(G, KelvinVoigt(1e-2, 1e-3))
    np.testing.assert_array_equal(plant_vector(G, ModelKelvinVoigt(1e-2, 1e-3)), p)
    assert p.size == 11 and p[-1] == 0.0  # no arm
    arms = plant_vector(G, GeneralizedMaxwell(1e-2, 1e-3, arms=[(0.02, 2e-4)]))
    np.testing.assert_array_equal(arms[:11], np.append(p[:10], 1.0))
    np.testing.assert_allclose(arms[11:], [0.02, 0.02 / 2e-4])


def test_python_control_linearization_of_a_zener_gives_the_spectrum_theory():
    """control.linearize of the five-state nlsys (jaws and one arm) at the grip point: its
    theta4/theta2 is the one instrument.spectrum predicts from the exact K* (Eq. 38)."""
    import control

    from instrument.equilibrium import operating_point_from_angles
    from instrument.samples import Zener
    from instrument.spectrum import theta_ratio_for_stiffness

    sample = Zener(k_inf=0.008, k1=0.012, c1=6e-3)
    op = equilibrium_for_torque(G, KelvinVoigt(sample.k_inf, 0.0), -2e-9)
    sys = nonlinear_system(G, sample)
    assert sys.nstates == 5
    x0 = np.array([op.theta2, 0.0, op.theta4, 0.0, 0.0])  # the arm relaxed at the grip
    u0 = np.array([op.tau2, 0.0])
    assert np.max(np.abs(sys.dynamics(0.0, x0, u0)[[1, 3]])) < 1e-9 * 2e-9 / G.inertia
    lin = control.linearize(sys, x0, u0)
    a, b, c = (np.asarray(m) for m in (lin.A, lin.B, lin.C))
    omega = np.array([1.0, 10.0, 100.0, 1000.0])
    h = []
    for w in omega:
        y = c @ np.linalg.solve(1j * w * np.eye(5) - a, b[:, 0])
        h.append(y[1] / y[0])
    op = operating_point_from_angles(G, op.theta2, op.theta4, op.tau2)
    expected = theta_ratio_for_stiffness(G, op, omega, sample.complex_stiffness(omega))
    np.testing.assert_allclose(np.array(h), expected, rtol=1e-4)


def test_rhs_equals_the_equations_with_theta3_from_arctan():
    """rhs (theta3's sine and cosine from Re and Im of BC) against Eqs. 9-15 written with
    theta3 = arctan2(Im, Re) and the sines of the angle differences."""
    from instrument.kinematics import closure
    from instrument.params import DEFAULT_GRIPPER as G
    from instrument.samples import Zener

    p = plant_vector(G, Zener(8e-3, 1.2e-2, 6e-4))
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = np.array([*rng.normal(0, 3e-4, 1), *rng.normal(0, 1e-2, 1), *rng.normal(0, 3e-4, 1),
                      *rng.normal(0, 1e-2, 1), *rng.normal(0, 1e-10, 1)])
        u = np.array([-rng.uniform(0, 4e-9), 0.0])
        th2t, th4t = G.theta2_hat + x[0], G.theta4_hat + x[2]
        u_t, th3 = closure(th2t, th4t, G.frame_length, G.jaw_length)
        l = G.jaw_length
        udot = x[1] * l * np.sin(th2t - th3) - x[3] * l * np.sin(th4t - th3)
        k1, rate1 = p[11], p[12]
        force = p[8] * (u_t - G.rest_length) + p[9] * udot + x[4]
        want = np.array([
            x[1], (u[0] - force * l * np.sin(th2t - th3) - G.hinge_damping * x[1]
                   - G.hinge_stiffness * x[0]) / G.inertia,
            x[3], (force * l * np.sin(th4t - th3) - G.hinge_damping * x[3]
                   - G.hinge_stiffness * x[2]) / G.inertia,
            k1 * udot - rate1 * x[4]])
        got = rhs(0.0, x, u, p)
        scale = np.array([1e-2, abs(want[1]) + 1e-3, 1e-2, abs(want[3]) + 1e-3, abs(want[4])])
        np.testing.assert_allclose(got / scale, want / scale, rtol=0, atol=1e-12)
