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
