"""The simulated gripper: the nonlinear plant under the device's digital real-time loop.

Between two samples of the loop (default 10 kHz) the comb-drive voltages are held (zero-order
hold) and the plant of Eqs. 13-15 is integrated exactly for its local linearization and to
second order in its nonlinearity by the exponential Euler (exponential Rosenbrock) step

.. math::  x_{n+1} = x_n + h\\,\\varphi_1(hA)\\, f(x_n, u_n), \\qquad \\varphi_1(z) = (e^z - 1)/z

where ``f`` is the exact nonlinear right-hand side (:func:`instrument.dynamics.rhs`) and ``A``
its Jacobian, refreshed whenever the jaws have moved by more than ``JACOBIAN_REFRESH_RAD``.
The state holds the jaws' angles and rates and, for a viscoelastic sample, the force of each
Maxwell arm of its realisation (:func:`instrument.dynamics.realise`; springpots by a Prony
fit over 1e-2 to 1e4 rad/s by default, ``band``): the arms are linear in their forces, so the
step stays exact for the linear part whatever the sample, and a Kelvin-Voigt sample (no
arm) runs exactly the four-state loop.
The step is exact for a linear plant and stable whatever the stiffness (the sample's damping
against the jaws' inertia gives eigenvalues down to -1e10 1/s, an explicit integrator would
need 1e6 times more steps). The whole loop (sensing noise and resolution, the PID of
:func:`instrument.controller.pid_step`, the square-root pre-distortion of the drive voltage,
its limit and DAC quantisation, the interlocks) runs compiled by numba. Besides the open-loop
torque and the PID on theta4 the loop holds jaw 2's own angle (``Drive("position")``, a PID
on theta2 with its own gains), the drive for samples without an equilibrium stiffness.

What a sample costs (issue 15): one evaluation of ``f``, whose sines and cosines of the jaws
are turned from those at the linearization point by the microradians the jaws moved since
(:func:`_turn`, exact to round-off), and one product by the step matrix; the drive's sines are
rotated by omega h per sample (:func:`_waveform_turned`). The step matrices are recomputed at a
re-linearization only (the Jacobian by central differences, phi1 and phi2 by balancing, Taylor
series, scaling and squaring).

Every run is replayable: the sensor noise comes from the ``rng`` passed in, time is the
sample counter, and the wall clock (``clock``, ``sleep``) is used for ``realtime`` pacing only.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Literal

import numba
import numpy as np
from numba.extending import register_jitable

from .config import NoiseConfig
from .controller import pid_step
from .device import (
    DRIVE_MODES,
    MAX_DRIVE_LINES,
    DeviceInfo,
    Drive,
    InterlockTripped,
    RegulatorSettings,
    SampleBlock,
)
from .dynamics import (
    N_JAW_STATES,
    P_D,
    P_L,
    P_TH2HAT,
    P_TH4HAT,
    P_UHAT,
    n_states,
    plant_vector,
    realise,
    rhs_into,
    rhs_trig_into,
    sample_force,
)
from .kinematics import closure
from .params import DEFAULT_GRIPPER, GripperParams
from .readout import ReadoutConventions
from .samples import DEFAULT_BAND, Realisation

__all__ = ["SimulatedGripper", "DAC_BITS", "JACOBIAN_REFRESH_RAD"]

DAC_BITS = 20  # resolution of the high-voltage drivers' DACs over [0, max_voltage]
JACOBIAN_REFRESH_RAD = 2e-5  # re-linearize when a jaw moved this much [rad]
JACOBIAN_REFRESH_STEPS = 4096  # ... or after this many steps
DEFAULT_NOISE = NoiseConfig()  # 1e-6 rad per sample
TAYLOR_ORDER = 12  # of exp, phi1 and phi2 after balancing and scaling to norm <= 1/2
TURN_MAX_RAD = 1e-3  # the jaws' sines are turned from the linearization point below this
SINE_RESYNC = 1024  # the drive's sines are turned sample by sample, recomputed this often

MODE_OFF, MODE_TORQUE, MODE_REGULATE, MODE_POSITION = 0, 1, 2, 3
_MODES = {"off": MODE_OFF, "torque": MODE_TORQUE, "regulate": MODE_REGULATE,
          "position": MODE_POSITION}
assert set(_MODES) == set(DRIVE_MODES)
FORCE_STEP = 1e-9  # [N], central-difference step of the arms' forces (rhs is linear in them)

TRIP_NONE, TRIP_VOLTAGE, TRIP_ANGLE, TRIP_STRAIN, TRIP_SATURATION = range(5)

# Layout of the loop's persistent state vector (the plant's own state is a separate array):
# the regulator, the last recorded torque and angles, the linearization point (angles, age in
# steps, the cosines and sines of the jaws' absolute angles there), the mean angles of the
# last step.
(S_INTEG, S_DFILT, S_PREV, S_SATTIME, S_TAU, S_MEAS4, S_XREF2, S_XREF4, S_AGE, S_TRIPVAL,
 S_AVG2, S_AVG4, S_PREV2, S_MEAS2, S_C2, S_S2, S_C4, S_S4) = range(18)
N_STATE = 18
# Regulator vector: theta4 PID (ki, kp, kd, derivative pole), theta2 PID (the same four).
C_THETA4, C_THETA2 = 0, 4
# Drive vector: mode, offset, amplitude, omega, t0, ramp_from, ramp_time, number of
# multisine lines, then (omega, amplitude, phase) of each line.
D_MODE, D_OFFSET, D_AMP, D_OMEGA, D_T0, D_FROM, D_RAMP, D_NLINES = range(8)
D_LINES = 8
N_DRIVE = D_LINES + 3 * MAX_DRIVE_LINES
# The drive's sines (the sine, then each line): sin and cos of the phase now, sin and cos of
# the phase advance per sample.
N_SINES = 4 * (1 + MAX_DRIVE_LINES)
# Limits vector: K_T, v_max, v_lsb, max angle, max strain, saturation timeout, resolution, h,
# integrating readout (1) or instantaneous (0), the plant's true K_T (L_KT is the device's).
L_KT, L_VMAX, L_VLSB, L_ANGLE, L_STRAIN, L_SATT, L_RES, L_H, L_INTEG, L_KT_TRUE = range(10)
_NO_NOISE = np.zeros((2, 0))  # an ideal readout

_INV_FACT = np.array([1.0 / math.factorial(k) for k in range(TAYLOR_ORDER + 3)])


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _matmul(a, b, out):
    """out = a @ b for small square matrices, by loops (no BLAS call per product)."""
    m = a.shape[0]
    if m == N_JAW_STATES:  # a Kelvin-Voigt sample: loops of a known length, unrolled
        for i in range(N_JAW_STATES):
            for j in range(N_JAW_STATES):
                out[i, j] = (a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
                             + a[i, 3] * b[3, j])
        return
    for i in range(m):
        for j in range(m):
            acc = 0.0
            for k in range(m):
                acc += a[i, k] * b[k, j]
            out[i, j] = acc


@numba.njit(cache=True, nogil=True)
def _balance(x):
    """Powers of two d (x = D y D^-1, D = diag(d)) that balance the rows and columns of x.

    The Parlett-Reinsch iteration (as LAPACK's gebal): the plant's states (rad, rad/s, N) give
    a Jacobian whose norm is far above its spectral radius; in the balanced basis the scaling
    and squaring needs fewer squarings. Powers of two make the similarity exact.
    """
    m = x.shape[0]
    y = x.copy()
    d = np.ones(m)
    done = False
    while not done:
        done = True
        for i in range(m):
            c = 0.0
            r = 0.0
            for j in range(m):
                if j != i:
                    c += abs(y[j, i])
                    r += abs(y[i, j])
            if c == 0.0 or r == 0.0:
                continue
            g = r / 2.0
            f = 1.0
            s = c + r
            while c < g:
                f *= 2.0
                c *= 4.0
            g = r * 2.0
            while c > g:
                f /= 2.0
                c /= 4.0
            if (c + r) / f < 0.95 * s:
                done = False
                d[i] *= f
                for j in range(m):
                    y[i, j] /= f
                    y[j, i] *= f
    return y, d


@numba.njit(cache=True, nogil=True, fastmath=True)
def _phis(x):
    """(phi1(X), phi2(X)) of a small square matrix by balancing, Taylor series, scaling and
    squaring.

    phi1(X) = X^-1 (e^X - I) and phi2(X) = X^-2 (e^X - I - X); the doubling formulas are
    phi1(2Y) = (e^Y phi1(Y) + phi1(Y)) / 2 and phi2(2Y) = (e^Y phi2(Y) + phi1(Y) + phi2(Y)) / 4.
    """
    m = x.shape[0]
    y, d = _balance(x)
    norm = 0.0
    for i in range(m):
        row = 0.0
        for j in range(m):
            row += abs(y[i, j])
        norm = max(norm, row)
    s = 0
    if norm > 0.5:
        s = int(math.ceil(math.log2(norm / 0.5)))
    y *= 1.0 / (2.0**s)
    e = np.eye(m)
    p1 = np.eye(m)
    p2 = 0.5 * np.eye(m)
    term = np.eye(m)
    tmp = np.empty((m, m))
    for k in range(1, TAYLOR_ORDER + 1):
        _matmul(term, y, tmp)  # Y^k
        term, tmp = tmp, term
        c0, c1, c2 = _INV_FACT[k], _INV_FACT[k + 1], _INV_FACT[k + 2]
        for i in range(m):
            for j in range(m):
                t = term[i, j]
                e[i, j] += t * c0  # Y^k / k!
                p1[i, j] += t * c1  # Y^k / (k+1)!
                p2[i, j] += t * c2  # Y^k / (k+2)!
    for _ in range(s):
        _matmul(e, p2, tmp)
        for i in range(m):
            for j in range(m):
                p2[i, j] = 0.25 * (tmp[i, j] + p1[i, j] + p2[i, j])
        _matmul(e, p1, tmp)
        for i in range(m):
            for j in range(m):
                p1[i, j] = 0.5 * (tmp[i, j] + p1[i, j])
        _matmul(e, e, tmp)
        e, tmp = tmp, e
    for i in range(m):  # back from the balanced basis: M[i, j] d[i] / d[j]
        for j in range(m):
            r = d[i] / d[j]
            p1[i, j] *= r
            p2[i, j] *= r
    return p1, p2


@numba.njit(cache=True, nogil=True)
def _step_matrices(x, u, p, h, phi, psi):
    """Fill phi = h phi1(h A) and psi = h phi2(h A), A the Jacobian of rhs at (x, u).

    The Jacobian is taken by central differences (exact up to round-off in the arms'
    forces, in which rhs is linear). With them one step is x(t + h) = x + phi f(x) and the
    mean of x over the step is x + psi f(x).
    """
    n = x.shape[0]
    jac = np.empty((n, n))
    scale = np.full(n, FORCE_STEP)
    scale[0], scale[1], scale[2], scale[3] = 1e-8, 1e-4, 1e-8, 1e-4
    xp = x.copy()
    xm = x.copy()
    fp = np.empty(n)
    fm = np.empty(n)
    for j in range(n):
        xp[j] = x[j] + scale[j]
        xm[j] = x[j] - scale[j]
        rhs_into(xp, u, p, fp)
        rhs_into(xm, u, p, fm)
        xp[j] = x[j]
        xm[j] = x[j]
        for i in range(n):
            jac[i, j] = (fp[i] - fm[i]) / (2.0 * scale[j])
    p1, p2 = _phis(h * jac)
    phi[:, :] = h * p1
    psi[:, :] = h * p2


@numba.njit(cache=True, nogil=True)
def _waveform(dv, t):
    """The drive's target at time t: ramped offset, sine and multisine lines (Drive)."""
    dt = t - dv[D_T0]
    base = dv[D_OFFSET]
    if dv[D_RAMP] > 0.0 and dt < dv[D_RAMP]:
        base = dv[D_FROM] + (dv[D_OFFSET] - dv[D_FROM]) * max(dt, 0.0) / dv[D_RAMP]
    value = base + dv[D_AMP] * math.sin(dv[D_OMEGA] * dt)
    for j in range(int(dv[D_NLINES])):
        k = D_LINES + 3 * j
        value += dv[k + 1] * math.sin(dv[k] * dt + dv[k + 2])
    return value


@numba.njit(cache=True, nogil=True, inline="always")
def _waveform_turned(dv, k, h, sines):
    """:func:`_waveform` at the k-th sample of the drive (t = t0 + k h), its sines turned.

    Each sine's phase advances by omega h per sample: sin and cos of the phase are rotated by
    that angle (four products) instead of evaluated, and evaluated afresh every
    ``SINE_RESYNC`` samples (the rotation's round-off, 1e-16 per sample, stays below 1e-13
    of the amplitude). ``sines`` (``N_SINES``) carries the rotation from sample to sample.
    """
    dt = k * h
    base = dv[D_OFFSET]
    if dv[D_RAMP] > 0.0 and dt < dv[D_RAMP]:
        base = dv[D_FROM] + (dv[D_OFFSET] - dv[D_FROM]) * dt / dv[D_RAMP]
    fresh = k % SINE_RESYNC == 0
    value = base
    for j in range(1 + int(dv[D_NLINES])):
        if j == 0:
            omega, amp, phase = dv[D_OMEGA], dv[D_AMP], 0.0
        else:
            q = D_LINES + 3 * (j - 1)
            omega, amp, phase = dv[q], dv[q + 1], dv[q + 2]
        if amp == 0.0:
            continue
        r = 4 * j
        if fresh:
            a = omega * dt + phase
            sines[r], sines[r + 1] = math.sin(a), math.cos(a)
            sines[r + 2], sines[r + 3] = math.sin(omega * h), math.cos(omega * h)
        else:
            sn, cs, sw, cw = sines[r], sines[r + 1], sines[r + 2], sines[r + 3]
            sines[r] = sn * cw + cs * sw
            sines[r + 1] = cs * cw - sn * sw
        value += amp * sines[r]
    return value


@register_jitable
def _turn(c0, s0, d):
    """cos and sin of a + d from c0 = cos a, s0 = sin a and a small turn d (|d| <= 1e-3).

    sin d and cos d by their Taylor series to d^3 and d^4: the rest, below d^5 / 120 = 1e-17,
    is under the round-off of sin and cos.
    """
    d2 = d * d
    sd = d - d * d2 * (1.0 / 6.0)
    cd = 1.0 - d2 * (0.5 - d2 * (1.0 / 24.0))
    return c0 * cd - s0 * sd, s0 * cd + c0 * sd


@numba.njit(cache=True, nogil=True, fastmath={"contract", "arcp"})
def _run(n0, n, xs, st, phi, psi, sines, p, dv, ctrl, lim, noise, out):
    """Advance the device loop by n samples from sample index n0.

    ``xs`` is the plant's state (jaws, then the arms' forces), updated in place; ``phi`` and
    ``psi`` the step's matrices at the linearization point, kept from call to call with
    ``st`` and ``sines``.

    The readout of sample i is the mean of the jaw angles over the interval that ends at it
    (an integrating capacitance-to-digital converter) when ``lim[L_INTEG]`` is 1, the
    instantaneous angles otherwise. ``noise`` (2, n) is added to it; an empty ``noise``
    (2, 0) is an ideal readout.

    The plant is re-linearized when a jaw moved by ``JACOBIAN_REFRESH_RAD`` from the
    linearization point or after ``JACOBIAN_REFRESH_STEPS``. Between two linearizations the
    jaws' sines and cosines are turned from those at the linearization point
    (:func:`_turn`, exact to round-off) instead of evaluated.

    Fills ``out[:, :count]`` with (t, theta2, theta4, tau2, v2) and returns
    ``(count, trip_code)``; on a trip the drive is switched off and the loop stops.
    """
    h = lim[L_H]
    kt = lim[L_KT]
    kt_true = lim[L_KT_TRUE]
    vmax = lim[L_VMAX]
    vlsb = lim[L_VLSB]
    res = lim[L_RES]
    angle_max = lim[L_ANGLE]
    integrating = lim[L_INTEG] > 0.0
    noisy = noise.shape[1] > 0
    tau_min = -kt * vmax * vmax
    x = xs.copy()
    dim = x.shape[0]
    u = np.zeros(2)
    fx = np.empty(dim)
    ulim = p[P_UHAT] * (1.0 - lim[L_STRAIN])  # the strain interlock's shortest length [m]
    l_jaw = p[P_L]
    th2hat = p[P_TH2HAT]
    th4hat = p[P_TH4HAT]
    n_t0 = round(dv[D_T0] / h)  # the sample at which the drive began
    mode = int(dv[D_MODE])
    # The loop's persistent state, kept in locals and written back when the loop ends.
    integ, dfilt, prev4, prev2 = st[S_INTEG], st[S_DFILT], st[S_PREV], st[S_PREV2]
    sattime, avg2, avg4 = st[S_SATTIME], st[S_AVG2], st[S_AVG4]
    xref2, xref4, age = st[S_XREF2], st[S_XREF4], st[S_AGE]
    c2r, s2r, c4r, s4r = st[S_C2], st[S_S2], st[S_C4], st[S_S4]
    tau_applied = st[S_TAU]
    m2 = st[S_MEAS2]
    m4 = st[S_MEAS4]
    count = n
    trip = TRIP_NONE
    for i in range(n):
        t = (n0 + i) * h
        # Capacitive readout: noise and resolution of the converter, in angle units.
        if integrating:
            m2 = avg2
            m4 = avg4
        else:
            m2 = x[0]
            m4 = x[2]
        if noisy:
            m2 += noise[0, i]
            m4 += noise[1, i]
        if res > 0.0:
            m2 = res * math.floor(m2 / res + 0.5)
            m4 = res * math.floor(m4 / res + 0.5)
        tau = 0.0
        if mode == MODE_TORQUE:
            tau = _waveform_turned(dv, n0 + i - n_t0, h, sines)
            if tau < tau_min:
                trip = TRIP_VOLTAGE
                st[S_TRIPVAL] = math.sqrt(-tau / kt)
            tau = min(tau, 0.0)  # a comb drive only pulls
        elif mode == MODE_REGULATE or mode == MODE_POSITION:
            ref = _waveform_turned(dv, n0 + i - n_t0, h, sines)
            if mode == MODE_REGULATE:
                tau, integ, dfilt, sat = pid_step(
                    ref, m4, integ, dfilt, prev4,
                    ctrl[C_THETA4], ctrl[C_THETA4 + 1], ctrl[C_THETA4 + 2], ctrl[C_THETA4 + 3],
                    h, tau_min,
                )
            else:
                # Jaw 2 holds its own angle: the same PID on theta2, with its own gains.
                tau, integ, dfilt, sat = pid_step(
                    ref, m2, integ, dfilt, prev2,
                    ctrl[C_THETA2], ctrl[C_THETA2 + 1], ctrl[C_THETA2 + 2], ctrl[C_THETA2 + 3],
                    h, tau_min,
                )
            sattime = sattime + h if sat == -1 else 0.0
            if sattime > lim[L_SATT]:
                trip = TRIP_SATURATION
                st[S_TRIPVAL] = sattime
        prev4 = m4
        prev2 = m2
        # Interlocks on what the device measures.
        if max(abs(m2), abs(m4)) > angle_max:
            trip = TRIP_ANGLE
            st[S_TRIPVAL] = max(abs(m2), abs(m4))
        # B and C move on circles of radius l: |BC| >= u^ - l (|m2| + |m4|), so the
        # closure is needed only when that bound reaches the interlock's length.
        if l_jaw * (abs(m2) + abs(m4)) > p[P_UHAT] - ulim:
            u_t, _ = closure(th2hat + m2, th4hat + m4, p[P_D], l_jaw)
            strain = (p[P_UHAT] - u_t) / p[P_UHAT]
            if strain > lim[L_STRAIN]:
                trip = TRIP_STRAIN
                st[S_TRIPVAL] = strain
        # Driver: pre-distorted voltage v = sqrt(|tau| / K_T), limited and quantised.
        v2 = 0.0
        if trip == TRIP_NONE:
            v2 = min(math.sqrt(-tau / kt), vmax)
            if vlsb > 0.0:
                v2 = vlsb * math.floor(v2 / vlsb + 0.5)
        tau_applied = -kt * v2 * v2  # Eq. 16, tau2 = -T2
        out[0, i] = t
        out[1, i] = m2
        out[2, i] = m4
        out[3, i] = tau_applied
        out[4, i] = v2
        # Plant over one sample with the voltage held (exponential Euler).
        u[0] = -kt_true * v2 * v2  # the torque the plant feels (Eq. 16)
        d2 = x[0] - xref2
        d4 = x[2] - xref4
        if abs(d2) <= TURN_MAX_RAD and abs(d4) <= TURN_MAX_RAD:
            c2, sn2 = _turn(c2r, s2r, d2)
            c4, sn4 = _turn(c4r, s4r, d4)
        else:
            c2, sn2 = math.cos(th2hat + x[0]), math.sin(th2hat + x[0])
            c4, sn4 = math.cos(th4hat + x[2]), math.sin(th4hat + x[2])
        rhs_trig_into(x, u, p, c2, sn2, c4, sn4, fx)
        age += 1.0
        if (
            abs(d2) > JACOBIAN_REFRESH_RAD
            or abs(d4) > JACOBIAN_REFRESH_RAD
            or age > JACOBIAN_REFRESH_STEPS
        ):
            _step_matrices(x, u, p, h, phi, psi)
            xref2 = x[0]
            xref4 = x[2]
            c2r, s2r = math.cos(th2hat + xref2), math.sin(th2hat + xref2)
            c4r, s4r = math.cos(th4hat + xref4), math.sin(th4hat + xref4)
            age = 0.0
        # Mean state over the step (what the converter integrates) and the next state, as
        # explicit products summed left to right (no temporary arrays in the hot loop).
        if integrating:
            a2 = x[0]
            a4 = x[2]
            for j in range(dim):
                a2 += psi[0, j] * fx[j]
                a4 += psi[2, j] * fx[j]
            avg2 = a2
            avg4 = a4
        # The jaws' accelerations come last in the sums: they are the last terms known.
        for r in range(dim):
            acc = x[r] + phi[r, 0] * fx[0] + phi[r, 2] * fx[2]
            for j in range(N_JAW_STATES, dim):
                acc += phi[r, j] * fx[j]
            x[r] = acc + phi[r, 1] * fx[1] + phi[r, 3] * fx[3]
        if trip != TRIP_NONE:
            dv[D_MODE] = MODE_OFF
            count = i + 1
            break
    xs[:] = x
    st[S_INTEG], st[S_DFILT], st[S_PREV], st[S_PREV2] = integ, dfilt, prev4, prev2
    st[S_SATTIME], st[S_AVG2], st[S_AVG4] = sattime, avg2, avg4
    st[S_XREF2], st[S_XREF4], st[S_AGE] = xref2, xref4, age
    st[S_C2], st[S_S2], st[S_C4], st[S_S4] = c2r, s2r, c4r, s4r
    st[S_TAU] = tau_applied
    st[S_MEAS4] = m4
    st[S_MEAS2] = m2
    return count, trip


class SimulatedGripper:
    """A faithful simulation of the tweezers behind the :class:`~instrument.device.Gripper`
    protocol.

    Parameters
    ----------
    sample : sample model
        The virtual sample between the jaws, unstressed at theta2 = theta4 = 0: any model of
        :mod:`instrument.samples` (Kelvin-Voigt, Maxwell, Zener, generalized Maxwell,
        fractional Kelvin-Voigt, power law), the plain :class:`instrument.params.KelvinVoigt`,
        or a :class:`~instrument.samples.Realisation`. Its Maxwell arms (at most
        :data:`instrument.samples.MAX_ARMS`) become states of the plant.
    params : GripperParams
        Device parameters (Table 1, comb geometry, interlock limits).
    rate_hz : float
        Rate of the device's real-time loop [Hz].
    noise : NoiseConfig or None
        Angle readout noise and resolution; None is an ideal device: no readout noise and
        no quantisation of the drive voltages either.
    rng : numpy.random.Generator
        Source of the sensor noise (seeded: the same seed replays the same run).
    pace : "fast" or "realtime"
        ``realtime`` makes :meth:`read` return no earlier than the samples would exist.
    clock, sleep : callables
        Wall clock [s] and sleep, used only for ``realtime`` pacing.
    dac_bits : int
        Resolution of the drive-voltage DACs (0: ideal). With an integral regulator holding
        the grip, a coarse DAC makes the loop hunt between two codes and ring the jaws'
        lightly damped common mode: 16 bits over 120 V gives ~1e-5 rad, 20 bits ~1e-6 rad.
    readout : "integrating" or "instantaneous"
        What a sample of the angle readout is: the mean over the conversion interval that ends
        at the sample (a capacitance-to-digital converter integrates charge; this is also its
        anti-aliasing filter: without it the jaws' inertial response to the drive's voltage
        steps aliases onto the excitation frequency and biases the phase of theta4/theta2 by
        about 2e-7 s x omega at 10 kHz), or the angle at the sample instant.
    band : (float, float)
        Band [rad/s] over which a springpot (fractional Kelvin-Voigt, power law) is realised
        by Maxwell arms (default :data:`instrument.samples.DEFAULT_BAND`, 1e-2 to 1e4 rad/s;
        the error of the realisation is its ``magnitude_error`` and ``phase_error``).
    torque_constant : float or None
        The K_T [N m/V^2] the device's firmware believes: it pre-distorts the voltage with it
        and records tau2 = -K_T v^2 with it, while the plant feels ``params``' own K_T (a
        fabricated device's truth). None: the two are the same.
    """

    def __init__(
        self,
        sample,
        *,
        params: GripperParams = DEFAULT_GRIPPER,
        rate_hz: float = 10_000.0,
        noise: NoiseConfig | None = DEFAULT_NOISE,
        rng: np.random.Generator | None = None,
        pace: Literal["fast", "realtime"] = "fast",
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        dac_bits: int = DAC_BITS,
        readout: Literal["integrating", "instantaneous"] = "integrating",
        band: tuple[float, float] = DEFAULT_BAND,
        torque_constant: float | None = None,
    ):
        if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        if pace not in ("fast", "realtime"):
            raise ValueError(f"pace must be 'fast' or 'realtime', got {pace!r}")
        if readout not in ("integrating", "instantaneous"):
            raise ValueError(f"readout must be 'integrating' or 'instantaneous', got {readout!r}")
        if noise is not None:
            noise.validate()
        self._params = params
        self._rate = float(rate_hz)
        self._h = 1.0 / self._rate
        self._noise = noise
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._pace = pace
        self._clock = clock
        self._sleep = sleep
        lim = params.limits
        kt_true = params.comb.torque_constant
        kt_dev = kt_true if torque_constant is None else float(torque_constant)
        if not (math.isfinite(kt_dev) and kt_dev > 0):
            raise ValueError(f"torque_constant must be a positive number, got {torque_constant!r}")
        self._readout = readout
        self._lim = np.array([
            kt_dev, lim.max_voltage,
            lim.max_voltage / (2**dac_bits - 1) if dac_bits > 0 and noise is not None else 0.0,
            lim.max_jaw_angle, lim.max_compression_strain, lim.saturation_timeout,
            noise.resolution if noise is not None else 0.0, self._h,
            1.0 if readout == "integrating" else 0.0, kt_true,
        ])
        self._band = band
        self._st = np.zeros(N_STATE)
        self._xs = np.zeros(N_JAW_STATES)
        self._dv = np.zeros(N_DRIVE)
        self._sines = np.zeros(N_SINES)
        self._ctrl = np.zeros(8)
        self.set_sample(sample)
        self.configure(RegulatorSettings())
        self._n = 0
        self._trip: str | None = None
        self._wall0: float | None = None

    # -- the Gripper protocol -------------------------------------------------------------
    @property
    def info(self) -> DeviceInfo:
        return DeviceInfo("simulated", "MEMS tweezers (simulated)", self._rate, self._params,
                          readout=ReadoutConventions(self._readout))

    def configure(self, regulator: RegulatorSettings) -> None:
        for name in ("ki", "kp", "kd", "derivative_cutoff_hz"):
            v = getattr(regulator, name)
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"regulator.{name} must be finite and >= 0, got {v!r}")
        for name in ("position_ki", "position_kp", "position_kd"):
            v = getattr(regulator, name)
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"regulator.{name} must be finite and >= 0, got {v!r}")
        alpha = math.exp(-2 * math.pi * regulator.derivative_cutoff_hz * self._h)
        self._ctrl[:] = (regulator.ki, regulator.kp, regulator.kd, alpha,
                         regulator.position_ki, regulator.position_kp, regulator.position_kd,
                         alpha)

    def drive(self, command: Drive) -> float:
        if self._trip is not None:
            raise InterlockTripped(self._trip)
        if command.mode not in _MODES:
            raise ValueError(f"drive mode must be one of {sorted(_MODES)}, got {command.mode!r}")
        for name in ("offset", "amplitude", "omega", "ramp"):
            v = getattr(command, name)
            if not math.isfinite(v):
                raise ValueError(f"drive.{name} must be finite, got {v!r}")
        if command.ramp < 0:
            raise ValueError("drive.ramp must be >= 0")
        lines = np.asarray(command.lines, float).reshape(-1, 3) if command.lines else \
            np.empty((0, 3))
        if len(lines) > MAX_DRIVE_LINES:
            raise ValueError(f"drive.lines: at most {MAX_DRIVE_LINES} lines")
        if not np.all(np.isfinite(lines)):
            raise ValueError("drive.lines must be finite (omega, amplitude, phase) triples")
        t0 = self._n * self._h
        mode = _MODES[command.mode]
        old_mode = int(self._dv[D_MODE])
        if mode == MODE_TORQUE:
            start = self._st[S_TAU]
        elif mode in (MODE_REGULATE, MODE_POSITION):
            meas = self._st[S_MEAS4] if mode == MODE_REGULATE else self._st[S_MEAS2]
            if old_mode == mode:
                start = _waveform(self._dv, t0)
            else:
                start = meas
                self._st[S_INTEG] = self._st[S_TAU]  # bumpless transfer
                self._st[S_DFILT] = 0.0
                self._st[S_PREV] = self._st[S_MEAS4]
                self._st[S_PREV2] = self._st[S_MEAS2]
            self._st[S_SATTIME] = 0.0
        else:
            start = 0.0
        self._dv[:] = 0.0
        self._dv[:D_LINES] = (mode, command.offset, command.amplitude, command.omega, t0, start,
                              command.ramp, len(lines))
        self._dv[D_LINES:D_LINES + lines.size] = lines.ravel()
        return t0

    def read(self, n: int) -> SampleBlock:
        if not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"read needs a positive number of samples, got {n!r}")
        if self._pace == "realtime" and self._wall0 is None:
            self._wall0 = self._clock() - self._n * self._h
        if self._noise is not None and self._noise.angle_std > 0:
            noise = self._rng.standard_normal((2, n))
            noise *= self._noise.angle_std
        else:
            noise = _NO_NOISE
        out = np.empty((5, n))
        count, trip = _run(self._n, n, self._xs, self._st, self._phi, self._psi, self._sines,
                           self._p, self._dv, self._ctrl, self._lim, noise, out)
        self._n += count
        reason = self._trip_reason(trip) if trip != TRIP_NONE else None
        if reason is not None:
            self._trip = reason
        if self._pace == "realtime" and self._wall0 is not None:
            wait = self._wall0 + self._n * self._h - self._clock()
            if wait > 0:
                self._sleep(wait)
        if count < n:
            out = out[:, :count].copy()
        # v4 (comb drive 4 is never driven) as zeros that cost nothing until read.
        return SampleBlock(*out, np.zeros(count), trip=reason)

    def stop(self) -> None:
        self._dv[:] = 0.0
        self._st[S_TAU] = 0.0

    def reset(self) -> None:
        self.stop()
        self._trip = None

    def close(self) -> None:
        self.stop()

    # -- simulator extras -----------------------------------------------------------------
    @property
    def sample(self):
        """The sample model between the jaws (as given)."""
        return self._sample

    @property
    def realisation(self) -> Realisation:
        """The spring, dashpot and Maxwell arms integrated for the sample."""
        return self._realisation

    def set_sample(self, sample) -> None:
        """Put another virtual sample between the jaws (takes effect at the next sample).

        The jaws keep their state; the new sample's length at rest is still the closure at
        theta2 = theta4 = 0, and its Maxwell arms start relaxed (zero force) at the
        present length.
        """
        real = realise(sample, self._band)
        p = plant_vector(self._params, real)
        dim = n_states(p)
        xs = np.zeros(dim)
        xs[:N_JAW_STATES] = self._xs[:N_JAW_STATES]
        self._sample = sample
        self._realisation = real
        self._p = p
        self._xs = xs
        self._phi = np.zeros((dim, dim))
        self._psi = np.zeros((dim, dim))
        self._st[S_XREF2] = self._st[S_XREF4] = math.inf  # force a new linearization

    @property
    def state(self) -> np.ndarray:
        """True plant state [theta2, w2, theta4, w4] (not visible to a real device's host)."""
        return self._xs[:N_JAW_STATES].copy()

    @property
    def arm_forces(self) -> np.ndarray:
        """Forces f_i [N] of the sample's Maxwell arms (tension positive; empty without arms)."""
        return self._xs[N_JAW_STATES:].copy()

    @property
    def sample_force(self) -> float:
        """The sample's force along BC [N], tension positive (a gripped sample pushes: < 0)."""
        return sample_force(self._xs, self._p)

    @property
    def voltages(self) -> tuple[float, float]:
        """Drive voltages (v2, v4) being applied now [V]."""
        kt = self._lim[L_KT]  # S_TAU is the recorded torque, K_T(device) v^2
        return math.sqrt(max(-self._st[S_TAU], 0.0) / kt), 0.0

    @property
    def tripped(self) -> str | None:
        return self._trip

    def _trip_reason(self, code: int) -> str:
        lim = self._params.limits
        val = self._st[S_TRIPVAL]
        t = self._n * self._h
        if code == TRIP_VOLTAGE:
            return (f"voltage limit at t = {t:.3f} s: the torque waveform needs {val:.1f} V on "
                    f"comb drive 2, above the {lim.max_voltage:g} V limit")
        if code == TRIP_ANGLE:
            return (f"jaw-angle limit at t = {t:.3f} s: a jaw turned {val:.2e} rad, beyond "
                    f"the {lim.max_jaw_angle:g} rad limit")
        if code == TRIP_STRAIN:
            return (f"compression-strain limit at t = {t:.3f} s: the sample is compressed "
                    f"{100 * val:.1f} %, beyond the {100 * lim.max_compression_strain:g} % limit")
        return (f"controller saturation timeout at t = {t:.3f} s: the regulator stayed at "
                f"the voltage limit for {val:.2f} s (limit {lim.saturation_timeout:g} s)")
