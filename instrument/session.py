"""The measurement sequence: grip, settle, stiffness, excitation per frequency, analysis.

:func:`run_measurement` drives any :class:`~instrument.device.Gripper` (simulated or
hardware-backed: it cannot tell them apart) through the protocol of the paper (Section 5,
Figs. 7 and 11) and emits typed events as it goes:

1. **grip** - the regulator gains come from the configuration or from the PID advisor
   (:func:`instrument.controller.advise_gains`, integral action with a gain margin of 3 over
   k in [1e-3, 1] N/m). With ``grip.theta4_ref`` the PID takes jaw 4 straight to that
   angle. Otherwise the torque on jaw 2 ramps quasi-statically to ``grip.tau2`` (the paper's
   manual grip, default -2e-9 N m) and the PID then holds the theta4 it reached. The grip is
   *settled* when theta4 stays within ``settle_tolerance`` of its target, and its drift is
   below it, over ``settle_window`` (detected, not a fixed wait).
2. **stiffness** - the regulator's mean torque is then held open loop (so that no loop noise
   or DAC hunting disturbs the jaws); after ten of the plant's slowest time constants (at the
   rough k of the grip and the most viscous sample of the range, since c is not known yet)
   ``static_time`` seconds are averaged (block A); Eq. 18 gives k (block B) with its std.
3. **excitation** - with ``excitation.frequencies = None`` (the default) the protocol first
   probes at 3, 30 and 300 rad/s (4 periods each), takes a rough c from them, and chooses four
   frequencies a factor 2 apart around the one where theta4/theta2 carries the most
   information on c per second (:func:`choose_frequencies`); the probes stay in the fit.
   Then for each frequency: torque mode, tau2 = tau2^0 + eps sin(omega t) open
   loop; reference mode, theta4_ref = theta4^0 + alpha sin(omega t) with the PID closed.
   The response is demodulated period by period until two consecutive estimates of
   theta4/theta2 agree to within their noise, and for at least ``settle_periods`` and ten of
   the plant's slowest time constants at the damping estimated so far (at most
   ``max_settle_periods``); then ``periods`` whole periods are acquired and demodulated.
4. **analysis** - direct (theta4/theta2) estimate of k and c with covariance, the paper's
   amplitude and phase inversions beside it (:mod:`instrument.analysis`).

The gripper is stopped (voltages to zero) whatever happens: completion, abort
(:class:`MeasurementAborted`), an interlock trip or a device error. Every sample leaves
through :class:`~instrument.events.Frames` events, in order, so a subscriber that stores them
keeps the data taken up to a failure.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from . import analysis
from .config import ProtocolConfig
from .controller import advise_gains
from .device import Drive, Gripper, InterlockTripped, RegulatorSettings, SampleBlock
from .equilibrium import operating_point_from_angles, stiffness_from_angles
from .events import Event, Frames, FrequencyEstimate, ResultReady, Status, StiffnessEstimate
from .linearization import frequency_response_map, state_space
from .params import GripperParams, KelvinVoigt
from .results import MeasurementResult, Phase

__all__ = ["run_measurement", "MeasurementAborted", "plan_duration", "choose_frequencies"]


class MeasurementAborted(RuntimeError):
    """The measurement was cancelled; the gripper has been stopped."""


# Convergence test of the excitation transient: two consecutive one-period estimates of
# theta4/theta2 must agree to this relative tolerance, or to 4 of their noise stds.
SETTLE_RTOL = 2e-5
# Noise cannot tell a slow creep from a settled grip within a few periods, so every wait also
# lasts at least this many of the linearized plant's slowest time constants (e^-10 ~ 5e-5),
# evaluated at the damping estimate so far, or at SLOW_C before there is one.
SETTLE_TIME_CONSTANTS = 10.0
SLOW_C = 0.1  # [N s/m], the most viscous sample of the specified range (MODEL.md)


def slowest_time_constant(params: GripperParams, op, k: float, c: float) -> float:
    """The open-loop plant's slowest time constant [s] at the grip point (linearized model)."""
    if not (math.isfinite(k) and k > 0 and math.isfinite(c) and c >= 0):
        return 0.0
    a = state_space(params, KelvinVoigt(k, c), op).A
    rates = -np.real(np.linalg.eigvals(a))
    rates = rates[rates > 0]
    return float(1.0 / np.min(rates)) if len(rates) else 0.0


@lru_cache(maxsize=8)
def _advised_ki(params: GripperParams, rate_hz: float) -> float:
    return advise_gains(params=params, rate_hz=rate_hz).settings.ki


PROBE_FREQUENCIES = (3.0, 30.0, 300.0)  # [rad/s], coarse sweep of the adaptive protocol
PROBE_PERIODS = 4  # periods acquired per probe frequency
ADAPTIVE_RANGE = (1.0, 600.0)  # [rad/s]: >= 1 to bound the time; well below the 4898 rad/s mode
PLANNED_FREQUENCIES = (5.0, 10.0, 20.0, 40.0)  # [rad/s], a middle guess for the first plan


def choose_frequencies(params: GripperParams, op, k: float, c: float) -> tuple[float, ...]:
    """Four frequencies [rad/s] where theta4/theta2 carries the most information on c.

    The direct estimator's information on c per second of acquisition at omega is, for white
    readout noise, proportional to |dH/dc|^2 |W11|^2 / (1 + |H|^2) (the variance of the ratio
    H = theta4/theta2 of two lock-in phasors, theta2's amplitude being |W11| eps). It is
    evaluated on a log grid at the static k and a rough c (from the probe sweep), and the
    frequencies are the best one times 2^-1.5, 2^-0.5, 2^0.5, 2^1.5, kept in ADAPTIVE_RANGE.
    """
    lo, hi = ADAPTIVE_RANGE
    grid = np.geomspace(lo, hi, 41)
    c = min(max(c, 1e-6), 1.0)
    rel = 1e-4
    w21, h = frequency_response_map(params, k, c, grid, op.theta2, op.theta4)
    _, hp = frequency_response_map(params, k, c * (1 + rel), grid, op.theta2, op.theta4)
    _, hm = frequency_response_map(params, k, c * (1 - rel), grid, op.theta2, op.theta4)
    dh = (hp - hm) / (2 * rel * c)
    score = np.abs(dh) ** 2 * np.abs(w21 / h) ** 2 / (1 + np.abs(h) ** 2)
    best = float(grid[int(np.argmax(score))])
    best = min(max(best, lo * 2**1.5), hi / 2**1.5)
    return tuple(float(f"{best * 2**e:.3g}") for e in (-1.5, -0.5, 0.5, 1.5))


def plan_duration(config: ProtocolConfig, frequencies=None) -> float:
    """Planned device time of the whole measurement [s] (for progress; settling may add).

    Without ``frequencies`` (adaptive protocol) the probes and four frequencies at the
    default ones' durations are planned.
    """
    grip = config.grip
    t = (grip.ramp_time if grip.theta4_ref is None else 0.0) + 2 * grip.settle_window
    t += config.static_time
    ex = config.excitation
    if frequencies is None:
        frequencies = PLANNED_FREQUENCIES  # re-planned once the probes have chosen
        for w in PROBE_FREQUENCIES:
            t += (ex.settle_periods + PROBE_PERIODS) * 2 * math.pi / w
    for w in frequencies:
        t += (ex.settle_periods + ex.periods) * 2 * math.pi / w
    return t


@dataclass
class _Recorder:
    """Reads blocks from the gripper, emits them, tracks progress, checks abort and trips."""

    gripper: Gripper
    emit: Callable[[Event], None]
    cancelled: Callable[[], bool]
    rate_hz: float
    block_n: int
    planned: float
    elapsed: float = 0.0
    phase: Phase = "grip"
    _last_progress: float = field(default=-1.0)
    _floor: float = field(default=0.0)

    def status(self, phase: Phase, message: str = "") -> None:
        self.phase = phase
        self.emit(Status(phase, self.progress, message))

    @property
    def progress(self) -> float:
        """Fraction of the planned device time done, never decreasing (plans may change)."""
        now = min(0.99, self.elapsed / self.planned) if self.planned > 0 else 0.0
        self._floor = max(self._floor, now)
        return self._floor

    def read(self, n: int) -> SampleBlock:
        """Read ``n`` samples in blocks of at most ``block_n``; return them joined."""
        blocks = []
        left = n
        while left > 0:
            if self.cancelled():
                raise MeasurementAborted("measurement aborted")
            block = self.gripper.read(min(left, self.block_n))
            left -= len(block)
            self.elapsed += len(block) / self.rate_hz
            self.emit(Frames(self.phase, block))
            blocks.append(block)
            if block.trip:
                raise InterlockTripped(block.trip)
            if len(block) == 0:
                break
            if self.progress - self._last_progress >= 0.01:
                self._last_progress = self.progress
                self.emit(Status(self.phase, self.progress))
        return SampleBlock.concatenate(blocks)


def _settle_grip(rec: _Recorder, target: float | None, config: ProtocolConfig) -> SampleBlock:
    """Read until theta4 settles (around ``target``, or anywhere if None); return the window."""
    grip = config.grip
    window_n = max(2, int(round(grip.settle_window * rec.rate_hz)))
    waited = 0.0
    while True:
        win = rec.read(window_n)
        waited += grip.settle_window
        half = len(win) // 2
        m1 = float(np.mean(win.theta4[:half]))
        m2 = float(np.mean(win.theta4[half:]))
        near = target is None or abs(m2 - target) <= grip.settle_tolerance
        if near and abs(m2 - m1) <= grip.settle_tolerance:
            return win
        if waited > grip.timeout:
            where = f"{m2:.3e} rad" + ("" if target is None else f" for a target of {target:.3e}")
            raise RuntimeError(
                f"the grip did not settle within {grip.timeout:g} s (theta4 at {where}); "
                "check the regulator gains or the grip target"
            )


def run_measurement(
    gripper: Gripper,
    config: ProtocolConfig,
    emit: Callable[[Event], None] = lambda event: None,
    cancelled: Callable[[], bool] = lambda: False,
) -> MeasurementResult:
    """Run one measurement of k and c on ``gripper``; return the result.

    Raises
    ------
    MeasurementAborted
        ``cancelled()`` turned true (checked between blocks of ``config.block_seconds``).
    InterlockTripped, DeviceError
        The device tripped or failed. In every case the gripper is stopped first.
    ValueError
        An invalid configuration (before anything is driven).
    """
    info = gripper.info
    params, rate = info.params, float(info.rate_hz)
    config.validate(params)
    ex = config.excitation
    freqs = ex.frequencies
    rec = _Recorder(
        gripper, emit, cancelled, rate, max(1, int(round(config.block_seconds * rate))),
        plan_duration(config, freqs),
    )
    try:
        return _sequence(gripper, config, rec, params, rate)
    finally:
        gripper.stop()


def _sequence(gripper, config: ProtocolConfig, rec: _Recorder, params, rate) -> MeasurementResult:
    ctl, grip, ex = config.controller, config.grip, config.excitation
    ki = ctl.ki if ctl.ki is not None else _advised_ki(params, rate)
    gripper.configure(RegulatorSettings(ki=ki, kp=ctl.kp, kd=ctl.kd))

    # 1. Grip (Fig. 7).
    rec.status("grip", f"gripping (regulator Ki = {ki:.3g} N m/(rad s))")
    if grip.theta4_ref is None:
        gripper.drive(Drive("torque", offset=grip.grip_torque, ramp=grip.ramp_time))
        rec.read(int(round(grip.ramp_time * rate)))
        win = _settle_grip(rec, None, config)
        target = float(np.mean(win.theta4[len(win) // 2:]))
        gripper.drive(Drive("regulate", offset=target))
    else:
        target = grip.theta4_ref
        gripper.drive(Drive("regulate", offset=target))
    win = _settle_grip(rec, target, config)
    tau_hold = float(np.mean(win.tau2[len(win) // 2:]))

    # 2. Stiffness: hold the torque open loop, let it relax, and average (blocks A and B).
    rec.status("stiffness", "holding the grip and averaging the jaw angles")
    gripper.drive(Drive("torque", offset=tau_hold))
    th2, th4 = float(np.mean(win.theta2)), float(np.mean(win.theta4))
    k_rough = float(stiffness_from_angles(params, th2, th4))
    relax = SETTLE_TIME_CONSTANTS * slowest_time_constant(
        params, operating_point_from_angles(params, th2, th4, tau_hold), k_rough, SLOW_C)
    if relax > 0:
        rec.planned += min(relax, grip.timeout)  # the plan did not know the sample yet
        rec.read(int(round(min(relax, grip.timeout) * rate)))
    static = rec.read(int(round(config.static_time * rate)))
    k_est, op, grip_data = analysis.analyse_grip(params, static)
    rec.emit(StiffnessEstimate(k_est, op))

    # 3. Excitation, one frequency at a time (Fig. 11).
    per_freq = []
    latest: MeasurementResult | None = None  # the analysis of what was measured so far
    freqs = ex.frequencies
    if freqs is None:
        # Adaptive protocol: a coarse sweep, a rough c, then the most informative frequencies.
        for omega in PROBE_FREQUENCIES:
            rec.status("excitation", f"probing at {omega:g} rad/s to choose the frequencies")
            latest = _excite(gripper, rec, params, op, k_est, grip_data, per_freq, latest,
                             omega, PROBE_PERIODS, config)
        c_rough = latest.damping.value if latest.damping is not None else math.nan
        if not math.isfinite(c_rough):  # a nan c would make choose_frequencies pick the lowest
            c_rough = 1e-3
        freqs = choose_frequencies(params, op, k_est.value, c_rough)
        rec.planned = rec.elapsed + sum((ex.settle_periods + ex.periods) * 2 * math.pi / w
                                        for w in freqs)
        rec.status("excitation", "chose " + ", ".join(f"{w:g}" for w in freqs) + " rad/s")
    for index, omega in enumerate(freqs):
        rec.status("excitation", f"exciting at {omega:g} rad/s ({index + 1} of {len(freqs)})")
        latest = _excite(gripper, rec, params, op, k_est, grip_data, per_freq, latest, omega,
                         ex.periods, config)

    # 4. Analysis.
    gripper.stop()
    rec.status("analysis", "estimating k and c")
    result = latest  # every frequency is in it: the last partial analysis is the final one
    rec.emit(ResultReady(result, final=True))
    rec.elapsed = rec.planned
    rec.emit(Status("done", 1.0, "measurement complete"))
    return result


def _excite(gripper, rec, params, op, k_est, grip_data, done, so_far, omega, periods, config):
    """Excite at omega, wait for the steady state, acquire ``periods`` periods, analyse.

    ``done`` (the data of the frequencies before) gets this frequency's data appended;
    ``so_far`` is their analysis. Returns the analysis with this frequency included.
    """
    ex = config.excitation
    if ex.mode == "torque":
        gripper.drive(Drive("torque", offset=op.tau2, amplitude=ex.amplitude * abs(op.tau2),
                            omega=omega))
    else:
        gripper.drive(Drive("regulate", offset=op.theta4, amplitude=ex.amplitude * abs(op.theta4),
                            omega=omega))
    index = len(done)
    period_n = 2 * math.pi / omega * rec.rate_hz
    c_guess = SLOW_C
    damping = so_far.damping if so_far is not None else None
    if damping is not None and math.isfinite(damping.value) and damping.value > 0:
        c_guess = min(SLOW_C, 2 * damping.value + 3 * damping.std)
    tau_slow = slowest_time_constant(params, op, k_est.value, c_guess)
    least = math.ceil(SETTLE_TIME_CONSTANTS * tau_slow * omega / (2 * math.pi))
    settled = _settle_excitation(rec, params, op, omega, period_n, k_est.value, config, index,
                                 least)
    block = rec.read(int(round(periods * period_n)))
    fdata = analysis.analyse_frequency(params, op, block, omega, ex.mode, k_est.value,
                                       settle_periods=settled)
    rec.emit(FrequencyEstimate(index, fdata.result, converged=True))
    done.append(fdata)
    partial = analysis.analyse_measurement(params, k_est, op, done, grip=grip_data)
    rec.emit(ResultReady(partial, final=False))
    return partial


def _settle_excitation(rec, params, op, omega, period_n, k_static, config, index,
                       least: int = 0) -> int:
    """Wait whole periods until the one-period estimates of theta4/theta2 converge.

    At least ``settle_periods`` and ``least`` periods, at most ``max_settle_periods``.
    """
    ex = config.excitation
    least = min(max(ex.settle_periods, least), ex.max_settle_periods)
    prev = None
    for p in range(1, ex.max_settle_periods + 1):
        block = rec.read(int(math.ceil(period_n)) + 1)  # one whole period at least
        fres = analysis.analyse_frequency(params, op, block, omega, ex.mode, k_static,
                                          settle_periods=p).result
        rec.emit(FrequencyEstimate(index, fres, converged=False))
        h = fres.theta4_over_theta2
        cur = h.magnitude * np.exp(1j * h.phase)
        if prev is not None and p >= least:
            tol = max(SETTLE_RTOL * abs(cur), 4 * math.hypot(h.magnitude_std,
                                                             h.magnitude * h.phase_std))
            if abs(cur - prev) <= tol:
                return p
        prev = cur
    return ex.max_settle_periods
