"""Independent references for identification: the simulator against closed forms of its own.

Nothing here uses ``instrument/linearization.py``, ``instrument/equilibrium.py``,
``instrument/demodulation.py`` or the estimators. The references are

- MODEL.md's reference table, read from the file (its printed digits);
- the grip equilibrium found by ``scipy.optimize.root`` on the nonlinear right-hand side
  :func:`instrument.dynamics.rhs` (Eqs. 13-15), and its Jacobian by central differences, so
  that theta4/tau2 = [(i omega I - A)^-1 B]_theta4 and theta4/theta2 come from a complex
  solve (the linear model of Eqs. 22-42, built without their closed forms);
- the exact discretisation of that linear model with the device's zero-order hold and its
  integrating readout (``scipy.linalg.expm`` of an augmented matrix), the sampled-data
  system the recorded ratios really obey, against :func:`instrument.analysis.sampled_data_factor`;
- the nonlinear simulator (noise off) at small amplitude, demodulated here by a linear least
  squares fit of a constant, a trend and three harmonics.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
from test_reference_values import ROWS, half_unit

from instrument.device import Drive
from instrument.dynamics import plant_vector, rhs
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt
from instrument.readout import sampled_data_factor
from instrument.simulator import SimulatedGripper

G = DEFAULT_GRIPPER
TAU0 = -2e-9  # [N m], the table's grip torque
DT = 1e-4  # [s], the device's 10 kHz loop


def equilibrium(k: float, c: float, tau2: float = TAU0) -> np.ndarray:
    """State ``[theta2, 0, theta4, 0]`` where rhs vanishes under ``[tau2, 0]`` (scipy root)."""
    p = plant_vector(G, KelvinVoigt(k, c))
    u = np.array([tau2, 0.0])
    scale = G.inertia / abs(tau2)  # accelerations to dimensionless residuals

    def residual(z):
        f = rhs(0.0, np.array([z[0] * 1e-3, 0.0, z[1] * 1e-3, 0.0]), u, p)
        return np.array([f[1], f[3]]) * scale

    sol = scipy.optimize.root(residual, np.zeros(2), method="hybr", options={"xtol": 1e-14})
    # Converged to round-off ("xtol too small" counts): the residual itself is the test.
    assert np.max(np.abs(residual(sol.x))) < 1e-12, sol
    return np.array([sol.x[0] * 1e-3, 0.0, sol.x[1] * 1e-3, 0.0])


def jacobians(k: float, c: float, x0: np.ndarray, tau2: float = TAU0):
    """(A, B) of rhs at (x0, [tau2, 0]) by central differences (rad, rad/s and N m steps)."""
    p = plant_vector(G, KelvinVoigt(k, c))
    u0 = np.array([tau2, 0.0])
    steps = np.array([1e-7, 1e-3, 1e-7, 1e-3])
    a = np.empty((4, 4))
    for j, h in enumerate(steps):
        e = np.zeros(4)
        e[j] = h
        a[:, j] = (rhs(0.0, x0 + e, u0, p) - rhs(0.0, x0 - e, u0, p)) / (2 * h)
    b = np.empty((4, 2))
    for j in range(2):
        e = np.zeros(2)
        e[j] = 1e-12
        b[:, j] = (rhs(0.0, x0, u0 + e, p) - rhs(0.0, x0, u0 - e, p)) / 2e-12
    return a, b


def continuous_ratios(a: np.ndarray, b: np.ndarray, omega: float) -> tuple[complex, complex]:
    """(theta4/tau2, theta4/theta2) of the linear model at omega [rad/s]."""
    x = np.linalg.solve(1j * omega * np.eye(4) - a, b[:, 0].astype(complex))
    return complex(x[2]), complex(x[2] / x[0])


def sampled_ratios(a: np.ndarray, b: np.ndarray, omega: float, dt: float = DT):
    """(theta4/tau2, theta4/theta2) of the recorded samples of the sampled-data system.

    Sample n records the torque held over [t_n, t_n + dt] and the mean angles over
    [t_n - dt, t_n]. With z = [x; u; integral of x], dz/dt = M z and expm(M dt) gives the
    state transition Ad, the held input's Bd and the integrals Phi1, Gamma1 over one step:
    x[n+1] = Ad x[n] + Bd u[n], y[n] = (Phi1 x[n-1] + Gamma1 u[n-1]) / dt, so that
    y/u = z^-1 (Phi1 (zI - Ad)^-1 Bd + Gamma1) / dt at z = exp(i omega dt).
    """
    m = np.zeros((9, 9))
    m[0:4, 0:4] = a
    m[0:4, 4] = b[:, 0]
    m[5:9, 0:4] = np.eye(4)
    e = scipy.linalg.expm(m * dt)
    ad, bd, phi1, gamma1 = e[0:4, 0:4], e[0:4, 4], e[5:9, 0:4], e[5:9, 4]
    z = np.exp(1j * omega * dt)
    x = np.linalg.solve(z * np.eye(4) - ad, bd.astype(complex))
    y = (phi1 @ x + gamma1) / (dt * z)
    return complex(y[2]), complex(y[2] / y[0])


def demodulate(t: np.ndarray, y: np.ndarray, omega: float) -> complex:
    """Complex amplitude of omega in y (least squares: constant, trend, 3 harmonics)."""
    cols = [np.ones_like(t), t - t.mean()]
    for n in (1, 2, 3):
        cols += [np.cos(n * omega * t), np.sin(n * omega * t)]
    coef, *_ = np.linalg.lstsq(np.column_stack(cols), y, rcond=None)
    return complex(coef[2], -coef[3])  # y ~ Re(A e^{i omega t})


def simulated_ratios(k: float, c: float, omega: float, eps: float = 0.01):
    """(theta4/tau2, theta4/theta2) of the noise-free simulator, tau2 = tau0 (1 + eps sin)."""
    x0 = equilibrium(k, c)
    a, _ = jacobians(k, c, x0)
    slowest = 1.0 / min(abs(np.linalg.eigvals(a).real))
    period = 2 * np.pi / omega
    sim = SimulatedGripper(KelvinVoigt(k, c), noise=None)
    sim.drive(Drive("torque", offset=TAU0, ramp=0.5))
    sim.read(int((0.5 + 30 * slowest) / DT))  # the transient is e^-30 of its size
    sim.drive(Drive("torque", offset=TAU0, amplitude=eps * abs(TAU0), omega=omega))
    settle = int(np.ceil(30 * slowest / period))
    periods = 4
    sim.read(int(round(settle * period / DT)))
    block = sim.read(int(round(periods * period / DT)))
    th2, th4, tau = (demodulate(block.t, v, omega) for v in (block.theta2, block.theta4, block.tau2))
    return th4 / tau, th4 / th2


def _rel(x: complex, ref: complex) -> float:
    return abs(x / ref - 1)


@pytest.mark.parametrize("row", ROWS, ids=lambda r: f"k={r[0]},c={r[1]},w={r[2]}")
def test_the_numerical_linear_model_reproduces_the_table(row):
    """Equilibrium by root finding, Jacobian by differences: the table's every digit."""
    k, c, omega = (float(x) for x in row[:3])
    x0 = equilibrium(k, c)
    a, b = jacobians(k, c, x0)
    w, h = continuous_ratios(a, b, omega)
    got = [x0[0], x0[2], abs(w), np.angle(w), abs(h), np.angle(h)]
    printed = [row[3], row[4], row[7], row[8], row[9], row[10]]
    for name, x, p in zip(["theta2", "theta4", "|W21|", "arg W21", "|H|", "arg H"], got, printed,
                          strict=True):
        assert abs(x - float(p)) <= half_unit(p) + 1e-9 * abs(float(p)), (name, x, p)


@pytest.mark.parametrize("k, c", [(1e-3, 1e-4), (1e-2, 1e-3), (1e-1, 1e-2), (1.0, 1e-1),
                                  (1.0, 1e-4), (1e-3, 1e-1)])
@pytest.mark.parametrize("omega", [1.0, 30.0, 300.0, 600.0, 3000.0])
def test_the_sampled_data_factor_matches_the_exact_discretisation(k, c, omega):
    """ZOH torque and integrating readout: W21 sinc^2(omega dt/2) e^{-i omega dt}.

    The exact sampled-data ratio also holds the plant's response at the aliases
    omega + 2 pi n / dt, which the factor neglects: measured 1.2e-6 of it at 600 rad/s and
    1.9e-5 at 3000 rad/s, growing as (omega dt)^2; the tolerance is 1e-3 (omega dt)^2 + 5e-8
    (the factor's own departure from 1 is omega dt in phase: a flipped phase is off by
    2 omega dt, 0.06 at 300 rad/s). theta4/theta2 is unchanged by the sampling to the same.
    """
    x0 = equilibrium(k, c)
    a, b = jacobians(k, c, x0)
    w, h = continuous_ratios(a, b, omega)
    wd, hd = sampled_ratios(a, b, omega)
    factor = sampled_data_factor(omega, DT)
    tol = 1e-3 * (omega * DT) ** 2 + 5e-8
    assert _rel(wd / w, factor) < tol, (wd / w, factor)
    assert _rel(hd, h) < tol, (hd, h)
    # The factor is not trivially 1 here: it would fail if its phase or magnitude were lost.
    assert abs(np.angle(factor) + omega * DT) < 1e-12
    assert abs(factor) == pytest.approx(np.sinc(omega * DT / 2 / np.pi) ** 2, rel=1e-12)


@pytest.mark.parametrize("row", ROWS, ids=lambda r: f"k={r[0]},c={r[1]},w={r[2]}")
def test_the_nonlinear_simulator_reproduces_the_table_at_small_amplitude(row):
    """theta4/theta2 straight from the table; theta4/tau2 after the exact sampled-data ratio.

    At 1 % of the grip torque the plant's nonlinearity changes the fundamental by about
    (5e-6 rad / 1e-2 rad)^2, and the exponential-Euler step is exact for the linear part:
    the simulator and the exact discretisation agree to 6e-9 (measured); tolerance 1e-7
    relative on the complex ratios. Against the table: 1e-6 plus what its printed digits
    allow (up to 1.4e-5, |H| of the k = 1e-3 row).
    """
    k, c, omega = (float(x) for x in row[:3])
    w_sim, h_sim = simulated_ratios(k, c, omega)
    x0 = equilibrium(k, c)
    a, b = jacobians(k, c, x0)
    w, h = continuous_ratios(a, b, omega)
    wd, hd = sampled_ratios(a, b, omega)
    assert _rel(h_sim, hd) < 1e-7, (h_sim, hd)
    assert _rel(w_sim, wd) < 1e-7, (w_sim, wd)
    # The table's complex ratios, and how far their printed digits let them be off.
    for sim_value, mag, arg in ((h_sim, row[9], row[10]), (w_sim * w / wd, row[7], row[8])):
        table = float(mag) * np.exp(1j * float(arg))
        printed = half_unit(mag) / float(mag) + half_unit(arg)
        assert _rel(sim_value, table) < 1e-6 + printed, (sim_value, table)



IDENTIFY = [(1e-3, 1e-4), (1e-3, 1e-1), (1e-2, 1e-3), (3e-2, 3e-3), (1.0, 1e-4), (1.0, 1e-1)]
OMEGAS = np.array([1.0, 5.0, 20.0, 100.0, 600.0])  # [rad/s]


def _sensitivities(k: float, c: float, x0: np.ndarray):
    """d ln|W21| / d ln c and d arg H / d ln c at OMEGAS, from the numerical model."""
    a, b = jacobians(k, c, x0)
    a2, b2 = jacobians(k, c * 1.01, x0)
    mag, phase = [], []
    for omega in OMEGAS:
        (w, h), (w2, h2) = continuous_ratios(a, b, omega), continuous_ratios(a2, b2, omega)
        mag.append(np.log(abs(w2) / abs(w)) / np.log(1.01))
        phase.append((np.angle(h2) - np.angle(h)) / np.log(1.01))
    return np.abs(mag), np.abs(phase)


@pytest.mark.parametrize("k, c", IDENTIFY, ids=[f"k={k:g},c={c:g}" for k, c in IDENTIFY])
def test_identification_from_independent_ratios_returns_the_true_sample(k, c):
    """The estimators fed theta4/theta2 and theta4/tau2 of the numerical linear model.

    The data come from the root-found grip and the differenced Jacobian, not from the
    closed forms the estimators invert, so an error in those (a coefficient's sign, a
    factor) shows up as a wrong k or c. Exact data: the direct fit over five frequencies
    gives the sample to 1e-6; the amplitude and the phase inversions, each at the frequency
    where its observable depends most on c (sensitivity s = d ln|W21|/d ln c, from 4e-4 at
    k = 1, c = 1e-4 to 1), give c to 1e-6 + 1e-8 / s (the model's 1e-8 relative accuracy
    magnified by 1/s).
    """
    from instrument.equilibrium import operating_point_from_angles
    from instrument.estimators import direct_estimate
    from instrument.inversion import damping_from_magnitude, damping_from_phase

    x0 = equilibrium(k, c)
    a, b = jacobians(k, c, x0)
    op = operating_point_from_angles(G, x0[0], x0[2], TAU0)
    ratios = [continuous_ratios(a, b, w) for w in OMEGAS]
    h = np.array([r[1] for r in ratios])
    fit = direct_estimate(G, op, OMEGAS, h, np.zeros((len(OMEGAS), 2, 2)))
    assert fit.k == pytest.approx(k, rel=1e-6) and fit.c == pytest.approx(c, rel=1e-6)

    s_mag, s_phase = _sensitivities(k, c, x0)
    j = int(np.argmax(s_mag))
    amp = damping_from_magnitude(G, op, k, OMEGAS[j], abs(ratios[j][0]), quantity="w21")
    assert amp.value == pytest.approx(c, rel=1e-6 + 1e-8 / s_mag[j]), (OMEGAS[j], amp)
    j = int(np.argmax(s_phase))
    phase = damping_from_phase(G, op, k, OMEGAS[j], float(np.angle(ratios[j][1])),
                               hint=c * 1.05)
    assert phase.value == pytest.approx(c, rel=1e-6 + 1e-8 / s_phase[j]), (OMEGAS[j], phase)
