"""Linearization about the grip point (Eqs. 22-42) checked against the nonlinear model."""

import control
import numpy as np
import pytest

from instrument.dynamics import plant_vector, rhs
from instrument.equilibrium import equilibrium_for_torque
from instrument.kinematics import closure_partials
from instrument.linearization import (
    coefficients,
    damping_affine,
    frequency_response_map,
    geometry_terms,
    state_space,
    theta_ratio,
    transfer_functions,
    w21,
)
from instrument.params import GripperParams, KelvinVoigt

G = GripperParams()
CASES = [(1e-3, 1e-4), (1e-2, 1e-3), (1e-2, 1e-2), (0.1, 1e-2), (1.0, 1e-1)]
OMEGAS = np.array([0.1, 1.0, 5.0, 50.0, 800.0, 4898.0, 3e4])


def _grip(k, c):
    s = KelvinVoigt(k, c)
    return s, equilibrium_for_torque(G, s, -2e-9)


def _numerical_jacobian(s, op):
    """Central differences of the nonlinear rhs in the state and in tau2."""
    p = plant_vector(G, s)
    x0 = np.array([op.theta2, 0.0, op.theta4, 0.0])
    u0 = np.array([op.tau2, 0.0])
    jac = np.empty((4, 4))
    for j, h in enumerate([1e-6, 1e-4, 1e-6, 1e-4]):
        dx = np.zeros(4)
        dx[j] = h
        jac[:, j] = (rhs(0, x0 + dx, u0, p) - rhs(0, x0 - dx, u0, p)) / (2 * h)
    du = np.array([1e-12, 0.0])
    b = (rhs(0, x0, u0 + du, p) - rhs(0, x0, u0 - du, p)) / 2e-12
    return jac, b[:, None]


@pytest.mark.parametrize(("k", "c"), CASES)
def test_closed_form_equals_numerical_jacobian(k, c):
    s, op = _grip(k, c)
    ss = state_space(G, s, op)
    jac, b = _numerical_jacobian(s, op)
    nonzero = np.abs(ss.A) > 0
    np.testing.assert_allclose(ss.A[nonzero], jac[nonzero], rtol=1e-6)
    assert np.all(np.abs(jac[~nonzero]) < 1e-9 * np.abs(ss.A).max())
    np.testing.assert_allclose(ss.B, b, rtol=1e-6, atol=1e-6 * np.abs(b).max())


@pytest.mark.parametrize(("k", "c"), CASES)
def test_w21_equals_the_state_space_transfer_function(k, c):
    s, op = _grip(k, c)
    co = coefficients(G, s, op)
    resp = state_space(G, s, op)(1j * OMEGAS)  # shape (2 outputs, 1 input, n)
    np.testing.assert_allclose(w21(co, OMEGAS), resp[1, 0], rtol=1e-9)
    np.testing.assert_allclose(theta_ratio(co, OMEGAS), resp[1, 0] / resp[0, 0], rtol=1e-9)
    # python-control's own conversion of the state-space model to transfer functions.
    tf = control.ss2tf(state_space(G, s, op))
    np.testing.assert_allclose(w21(co, OMEGAS), tf[1, 0](1j * OMEGAS), rtol=1e-8)
    np.testing.assert_allclose(theta_ratio(co, OMEGAS),
                               tf[1, 0](1j * OMEGAS) / tf[0, 0](1j * OMEGAS), rtol=1e-8)
    # ... and the numerical-Jacobian plant, built without the coefficients, agrees too.
    jac, b = _numerical_jacobian(s, op)
    num = control.ss(jac, b, [[1.0, 0, 0, 0], [0, 0, 1.0, 0]], np.zeros((2, 1)))(1j * OMEGAS)
    np.testing.assert_allclose(w21(co, OMEGAS), num[1, 0], rtol=1e-6)
    np.testing.assert_allclose(theta_ratio(co, OMEGAS), num[1, 0] / num[0, 0], rtol=1e-6)


@pytest.mark.parametrize(("k", "c"), CASES)
def test_transfer_function_objects(k, c):
    s, op = _grip(k, c)
    co = coefficients(G, s, op)
    tf_w, tf_h = transfer_functions(G, s, op)
    assert isinstance(tf_w, control.TransferFunction)
    np.testing.assert_allclose(tf_w(1j * OMEGAS), w21(co, OMEGAS), rtol=1e-9)
    np.testing.assert_allclose(tf_h(1j * OMEGAS), theta_ratio(co, OMEGAS), rtol=1e-9)
    mag, phase, _ = control.frequency_response(tf_w, OMEGAS)
    np.testing.assert_allclose(mag, np.abs(w21(co, OMEGAS)), rtol=1e-9)
    # W21 has a positive DC gain (theta4 follows tau2 with the same sign) equal to the ratio of
    # the static responses.
    assert tf_w.dcgain() > 0
    assert w21(co, 0.0).real == pytest.approx(tf_w.dcgain(), rel=1e-12)


def test_dc_gain_and_poles_match_the_model_description():
    s, op = _grip(1e-2, 1e-3)
    tf_w, _ = transfer_functions(G, s, op)
    assert tf_w.dcgain() == pytest.approx(2e5, rel=0.2)  # about 2e5 rad/(N m)
    poles = control.poles(tf_w)
    resonant = poles[np.argmax(poles.imag)]
    assert resonant.real == pytest.approx(-49.6, rel=1e-3)  # c2 / (2 I)
    assert resonant.imag == pytest.approx(4898, rel=1e-3)  # sqrt(k2 / I)
    assert np.all(poles.real < 0)


def test_frequency_response_map_broadcasts_the_scalar_functions():
    k = np.geomspace(1e-3, 1.0, 4)[:, None, None]
    c = np.geomspace(1e-4, 1e-1, 3)[None, :, None]
    omega = OMEGAS[None, None, :]
    ops = [equilibrium_for_torque(G, KelvinVoigt(float(kk), 0.0), -2e-9) for kk in k.ravel()]
    th2 = np.array([o.theta2 for o in ops])[:, None, None]
    th4 = np.array([o.theta4 for o in ops])[:, None, None]
    wmap, hmap = frequency_response_map(G, k, c, omega, th2, th4)
    assert wmap.shape == hmap.shape == (4, 3, len(OMEGAS))
    for i, kk in enumerate(k.ravel()):
        for j, cc in enumerate(c.ravel()):
            s = KelvinVoigt(float(kk), float(cc))
            co = coefficients(G, s, ops[i])
            np.testing.assert_allclose(wmap[i, j], w21(co, OMEGAS), rtol=1e-12)
            np.testing.assert_allclose(hmap[i, j], theta_ratio(co, OMEGAS), rtol=1e-12)


def test_geometry_terms_use_the_closure_partials():
    gt = geometry_terms(G, -6e-3, -4e-4)
    want = closure_partials(G.theta2_hat - 6e-3, G.theta4_hat - 4e-4, G.frame_length, G.jaw_length)
    np.testing.assert_allclose([gt.U2, gt.U4, gt.T2, gt.T4], want, rtol=1e-15)
    assert gt.u0 < 0



@pytest.mark.parametrize("k", [1e-3, 1e-2, 1.0])
def test_damping_affine_equals_the_full_map(k):
    """The c-factored W21 and H agree with frequency_response_map over the whole bracket."""
    op = equilibrium_for_torque(G, KelvinVoigt(k, 0.0), -2e-9)
    omega = np.geomspace(0.3, 3000.0, 9)[:, None]
    c = np.geomspace(1e-6, 10.0, 41)[None, :]
    affine = damping_affine(G, k, omega, op.theta2, op.theta4)
    w, h = frequency_response_map(G, k, c, omega, op.theta2, op.theta4)
    # W21's denominator cancels as the sample turns rigid (c omega >> k): round-off 1e-11 there
    np.testing.assert_allclose(affine.w21(c), w, rtol=1e-10)
    np.testing.assert_allclose(affine.theta_ratio(c), h, rtol=1e-13)
    small = c <= 1e-2
    np.testing.assert_allclose(affine.w21(c)[:, small[0]], w[:, small[0]], rtol=1e-13)


def test_one_grip_point_s_compiled_terms_are_the_array_ones_to_the_last_bit():
    # geometry_terms takes a compiled path for floats; the numpy path for arrays
    from instrument.linearization import geometry_terms

    rng = np.random.default_rng(11)
    fields = ("u0", "s2", "s4", "cos2", "cos4", "U2", "U4", "T2", "T4")
    for a, b in rng.normal(scale=0.02, size=(300, 2)):
        one = geometry_terms(G, float(a), np.float64(b))
        arr = geometry_terms(G, np.array([a]), np.array([b]))
        assert [getattr(one, f) for f in fields] == [getattr(arr, f)[0] for f in fields]
        assert all(isinstance(getattr(one, f), np.float64) for f in fields)


def test_a_grip_point_s_terms_are_kept_per_four_bar_and_rotations():
    """A point asked for again is the same (immutable) object; another four-bar, or another
    rotation, gets its own terms, equal to the ones computed afresh; the store is bounded."""
    import dataclasses

    from instrument import linearization as L

    first = L.geometry_terms(G, 1e-3, -2e-3)
    assert L.geometry_terms(G, 1e-3, np.float64(-2e-3)) is first
    other = dataclasses.replace(G, jaw_length=G.jaw_length * 1.001)
    moved = L.geometry_terms(other, 1e-3, -2e-3)
    L._POINTS.clear()
    assert moved == L.geometry_terms(other, 1e-3, -2e-3) and moved != first
    assert L.geometry_terms(G, 1e-3, -2e-3) == first
    # a parameter outside the four-bar (the hinges) does not change the geometry
    assert L.geometry_terms(dataclasses.replace(G, hinge_stiffness=1e-6), 1e-3, -2e-3) is \
        L.geometry_terms(G, 1e-3, -2e-3)
    for i in range(L._POINTS_KEPT + 10):
        L.geometry_terms(G, 1e-6 * i, 0.0)
    assert len(L._POINTS) <= L._POINTS_KEPT
