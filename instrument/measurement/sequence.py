"""The measurement sequence: grip, settle, stiffness, excitation per frequency, analysis.

One run is a :class:`MeasurementRun`: the state of the measurement as it goes (the
gripper, the configuration, the reader of blocks, the grip point and what has been measured
so far), with one method per step. Planning lives in :mod:`.planning`, settling in
:mod:`.settling`, reading the device in :mod:`.recorder`.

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
   If the grip still creeps then (a fluid or a springpot, which flows under any constant
   torque: :data:`~instrument.analysis.CREEP_SIGMA`), jaw 2 is held where it is by the
   position drive (PID on theta2), the sample's force relaxes instead of flowing, the static
   block is averaged again at the held position, and the excitation drives jaw 2's position
   reference (theta2_ref = theta2^0 + ``amplitude`` |theta2^0| sin(omega t)); no equilibrium
   stiffness is reported.
3. **excitation** - with ``excitation.frequencies = None`` (the default) the protocol first
   probes at 3, 30 and 300 rad/s (4 periods each), takes a rough c from them, and chooses four
   frequencies a factor 2 apart around the one where theta4/theta2 carries the most
   information on c per second (:func:`~instrument.measurement.planning.choose_frequencies`); the probes stay in the fit.
   Then for each frequency: torque mode, tau2 = tau2^0 + eps sin(omega t) open
   loop; reference mode, theta4_ref = theta4^0 + alpha sin(omega t) with the PID closed.
   The response is demodulated period by period until two consecutive estimates of
   theta4/theta2 agree to within their noise, and for at least ``settle_periods`` and ten of
   the plant's slowest time constants at the damping estimated so far (at most
   ``max_settle_periods``); then ``periods`` whole periods are acquired and demodulated.
   With ``config.target`` (:mod:`.target`) the probe is followed by an information-weighted
   multisine acquired in stages until the Fisher-predicted std of k or c meets the target
   or its time limit is reached (:meth:`MeasurementRun.acquire_to_target`).
4. **analysis** - direct (theta4/theta2) estimate of k and c with covariance, the paper's
   amplitude and phase inversions beside it (:mod:`instrument.analysis`).

The gripper is stopped (voltages to zero) whatever happens: completion, abort
(:class:`~instrument.measurement.recorder.MeasurementAborted`), an interlock trip or a device error. Every sample leaves
through :class:`~instrument.events.Frames` events, in order, so a subscriber that stores them
keeps the data taken up to a failure.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from .. import analysis
from ..analysis import FrequencyData, GripData
from ..config import ProtocolConfig
from ..controller import advise_gains
from ..device import Drive, Gripper, RegulatorSettings, SampleBlock
from ..equilibrium import operating_point_from_angles, stiffness_from_angles
from ..events import Event, FrequencyEstimate, ResultReady, Status, StiffnessEstimate
from ..excitation import design_multisine, spread_lines
from ..params import GripperParams
from ..results import Estimate, MeasurementResult, OperatingPoint, TargetOutcome
from ..spectroscopy import with_model_fits
from ..uncertainty import Recorded, device_inputs, with_budget
from .planning import (
    ADAPTIVE_RANGE,
    MULTISINE_PROBE,
    MULTISINE_PROBE_PERIODS,
    PROBE_FREQUENCIES,
    PROBE_PERIODS,
    choose_frequencies,
    excitation_duration,
    multisine_duration,
    plan_duration,
)
from .recorder import BlockReader
from .settling import (
    SETTLE_TIME_CONSTANTS,
    SLOW_C,
    settle_excitation,
    settle_grip,
    slowest_time_constant,
)
from .target import (
    ETA_MAX,
    LEAST_K,
    first_stage,
    informative_multisine,
    next_stage,
    noise_from_lines,
    quantity_variance,
)

__all__ = ["run_measurement", "MeasurementRun"]


NOISE_FLOOR = 1e-6  # [rad] the readout noise a target assumes where the residuals show none


def _noise_floor(noise: float | None) -> float:
    """The readout noise [rad] a target's Fisher bound is computed at: the lock-in residuals'
    ``noise``, or NOISE_FLOOR where they show none (a noise-free simulation)."""
    return noise if noise is not None and math.isfinite(noise) and noise > 0 else NOISE_FLOOR


@lru_cache(maxsize=8)
def _advised_ki(params: GripperParams, rate_hz: float) -> float:
    return advise_gains(params=params, rate_hz=rate_hz).settings.ki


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
    config.validate(info.params)
    run = MeasurementRun.start(gripper, config, emit, cancelled)
    try:
        return run.run()
    finally:
        gripper.stop()


@dataclass
class MeasurementRun:
    """One measurement as it goes: the device, its configuration, and what is known so far."""

    gripper: Gripper
    config: ProtocolConfig
    reader: BlockReader
    params: GripperParams
    rate: float  # [Hz], the device's loop rate
    op: OperatingPoint | None = None  # the grip point, once the stiffness block is in
    k_static: Estimate | None = None  # k from the static grip (block B)
    grip: GripData | None = None  # the held grip's means and covariances
    measured: list[FrequencyData] = field(default_factory=list)  # one per frequency so far
    latest: MeasurementResult | None = None  # the analysis of what was measured so far
    c_plan: float | None = None  # [N s/m], a rough c from the multisine probe (planning only)
    grip_done_at: float = 0.0  # [s] of device time when the grip had settled
    creeping: bool = False  # the grip crept under a constant torque: jaw 2 is held in position
    probed_at: float | None = None  # [s] of device time at the end of the multisine probe
    noise_plan: float | None = None  # [rad] readout noise per sample from the probe (planning)
    c_probe: float | None = None  # [N s/m] the probe's c itself (c_plan is inflated for waits)
    target_outcome: TargetOutcome | None = None  # how the acquisition to a target ended

    @classmethod
    def start(cls, gripper: Gripper, config: ProtocolConfig,
              emit: Callable[[Event], None], cancelled: Callable[[], bool]) -> MeasurementRun:
        info = gripper.info
        rate = float(info.rate_hz)
        block_n = max(1, int(round(config.block_seconds * rate)))
        reader = BlockReader(gripper, emit, cancelled, rate, block_n,
                             plan_duration(config, config.excitation.frequencies))
        return cls(gripper, config, reader, info.params, rate)

    # -- the sequence ----------------------------------------------------------------------
    def run(self) -> MeasurementResult:
        """Grip, stiffness, excitation, analysis; returns the final result."""
        tau_hold, window = self.grip_sample()
        ex = self.config.excitation
        if self.config.target is not None:
            self.measure_stiffness(tau_hold, window,
                                   c_relax=self.probe_multisine(tau_hold, window))
            self.acquire_to_target()
            return self.finish()
        if ex.waveform == "multisine" and ex.frequencies is None:
            # No idle relaxation at the most viscous c of the range: probe while the held
            # grip relaxes, then wait only what the probed c asks for.
            probed = self.probe_multisine(tau_hold, window)
            self.measure_stiffness(tau_hold, window, c_relax=probed)
        else:
            self.measure_stiffness(tau_hold, window)
        for omega, periods in self.excitation_plan():
            if isinstance(omega, tuple):
                self.excite_multisine(omega, periods)
            else:
                self.excite(omega, periods)
        return self.finish()

    def grip_sample(self):
        """1. Grip (Fig. 7): ramp the torque or regulate to theta4_ref until settled.

        Returns the torque that holds the grip [N m] and the settled window.
        """
        ctl, grip, rate, reader = self.config.controller, self.config.grip, self.rate, self.reader
        ki = ctl.ki if ctl.ki is not None else _advised_ki(self.params, rate)
        self.gripper.configure(RegulatorSettings(ki=ki, kp=ctl.kp, kd=ctl.kd))
        reader.status("grip", f"gripping (regulator Ki = {ki:.3g} N m/(rad s))")
        if grip.theta4_ref is None:
            self.gripper.drive(Drive("torque", offset=grip.grip_torque, ramp=grip.ramp_time))
            reader.read(int(round(grip.ramp_time * rate)))
            win = settle_grip(reader, None, self.config)
            target = float(np.mean(win.theta4[len(win) // 2:]))
            self.gripper.drive(Drive("regulate", offset=target))
        else:
            target = grip.theta4_ref
            self.gripper.drive(Drive("regulate", offset=target))
        win = settle_grip(reader, target, self.config)
        self.grip_done_at = reader.elapsed
        return float(np.mean(win.tau2[len(win) // 2:])), win

    def probe_multisine(self, tau_hold: float, window) -> float:
        """2a. (adaptive multisine) The probe lines at once around the held grip torque.

        Played while the grip relaxes, analysed at the grip window's operating point; returns
        a rough c [N s/m] (SLOW_C if the probe resolved none): what plans the relaxation wait
        and the lines. The probe is planning only: it is not part of the result.
        """
        reader, params = self.reader, self.params
        reader.status("stiffness", "probing at " + ", ".join(
            f"{w:g}" for w in MULTISINE_PROBE) + " rad/s at once while the grip relaxes")
        th2, th4 = float(np.mean(window.theta2)), float(np.mean(window.theta4))
        op = operating_point_from_angles(params, th2, th4, tau_hold)
        k_rough = float(stiffness_from_angles(params, th2, th4))
        signal = design_multisine(MULTISINE_PROBE, self.config.excitation.amplitude * abs(tau_hold))
        self.gripper.drive(Drive("torque", offset=tau_hold, lines=signal.lines))
        period_n = signal.period * reader.rate_hz
        reader.read(int(round(period_n)))  # one period for the switch-on transient
        block = reader.read(int(round(MULTISINE_PROBE_PERIODS * period_n)))
        probes = analysis.analyse_multisine(params, op, block, signal.omegas, "torque", k_rough,
                                            readout=self.gripper.info.readout)
        k_est = Estimate("stiffness", k_rough, math.inf, "static")
        self.noise_plan = noise_from_lines(probes)
        rough = analysis.analyse_measurement(params, k_est, op, probes).damping
        if rough is None or not (math.isfinite(rough.value) and rough.value > 0):
            self.c_plan = SLOW_C
        else:
            self.c_plan = min(SLOW_C, 2 * rough.value + 3 * rough.std)
            self.c_probe = min(SLOW_C, rough.value)
        self.probed_at = reader.elapsed
        return self.c_plan

    def measure_stiffness(self, tau_hold: float, window, c_relax: float = SLOW_C) -> Estimate:
        """2. Hold the torque open loop, let the sample relax, average (blocks A and B).

        The wait is SETTLE_TIME_CONSTANTS of the slowest time constant at ``c_relax`` [N s/m]
        (the most viscous c of the range unless a probe said less), less the time the grip
        has already been held by a probe.
        """
        reader, params, rate, grip = self.reader, self.params, self.rate, self.config.grip
        reader.status("stiffness", "holding the grip and averaging the jaw angles")
        self.gripper.drive(Drive("torque", offset=tau_hold))
        th2, th4 = float(np.mean(window.theta2)), float(np.mean(window.theta4))
        k_rough = float(stiffness_from_angles(params, th2, th4))
        op_rough = operating_point_from_angles(params, th2, th4, tau_hold)
        settle = SETTLE_TIME_CONSTANTS * slowest_time_constant(params, op_rough, k_rough, c_relax)
        relax, static_time = settle, self.config.static_time
        if self.probed_at is not None:  # held, with the zero-mean probe on it, since the grip
            relax -= self.probed_at - self.grip_done_at
            # Switching the probe off leaves its response to decay freely: the block's first
            # ten time constants at the probed c are not averaged (within the block's time
            # while at most half of it; beyond, waited before it).
            off = settle if self.c_probe is None else SETTLE_TIME_CONSTANTS * \
                slowest_time_constant(params, op_rough, k_rough, self.c_probe)
            if off <= 0.5 * static_time:
                static_time -= off
            relax = max(relax, off)
        if relax > 0:
            wait = min(relax, grip.timeout)
            reader.planned += wait  # the plan did not know the sample yet
            reader.read(int(round(wait * rate)))
        static = reader.read(int(round(static_time * rate)))
        self.k_static, self.op, self.grip = analysis.analyse_grip(params, static)
        if self.grip.creep_sigma > analysis.CREEP_SIGMA:
            self.hold_position(static)
        reader.emit(StiffnessEstimate(self.k_static, self.op))
        return self.k_static

    def hold_position(self, static) -> None:
        """2b. A grip that creeps under a constant torque: hold jaw 2 where it is instead.

        The position drive (PID on theta2) holds the mean theta2 of the creeping block; the
        sample's force relaxes instead of flowing (until theta4 settles, as the grip does),
        and the static block is averaged again there: the operating point of the spectrum.
        """
        reader, rate = self.reader, self.rate
        reader.status("stiffness", f"the grip creeps ({self.grip.creep_sigma:.0f} std): holding "
                      "jaw 2's position instead of its torque")
        self.creeping = True
        self.gripper.drive(Drive("position", offset=float(np.mean(static.theta2))))
        settle_grip(reader, None, self.config)
        static = reader.read(int(round(self.config.static_time * rate)))
        self.k_static, self.op, self.grip = analysis.analyse_grip(self.params, static)

    def _drive_offset(self) -> tuple[str, float]:
        """The excitation's drive mode and the offset it oscillates about (unit of the mode)."""
        if self.creeping:
            return "position", self.op.theta2
        if self.config.excitation.mode == "torque":
            return "torque", self.op.tau2
        return "regulate", self.op.theta4

    def _noise(self) -> str | None:
        """The lock-in's noise model: the position loop colours the noise like the regulator."""
        return "local" if self.creeping else None

    def excitation_plan(self):
        """3. The frequencies and periods to excite, in order (adaptive: probes first).

        Yields ``(omega, periods)`` for a stepped sine, ``(omegas, periods)`` (a tuple of the
        lines, periods of their fundamental) for a multisine.
        """
        ex, reader = self.config.excitation, self.reader
        if ex.waveform == "multisine":
            yield from self._multisine_plan()
            return
        freqs = ex.frequencies
        if freqs is None:
            # Adaptive protocol: a coarse sweep, a rough c, then the most informative frequencies.
            for omega in PROBE_FREQUENCIES:
                reader.status("excitation", f"probing at {omega:g} rad/s to choose the frequencies")
                yield omega, PROBE_PERIODS
            damping = self.latest.damping if self.latest is not None else None
            c_rough = damping.value if damping is not None else math.nan
            if not math.isfinite(c_rough):  # a nan c would make choose_frequencies pick the lowest
                c_rough = 1e-3
            freqs = choose_frequencies(self.params, self.op, self.k_static.value, c_rough)
            reader.planned = reader.elapsed + excitation_duration(self.config, freqs)
            reader.status("excitation", "chose " + ", ".join(f"{w:g}" for w in freqs) + " rad/s")
        for index, omega in enumerate(freqs):
            reader.status("excitation", f"exciting at {omega:g} rad/s ({index + 1} of {len(freqs)})")
            yield omega, ex.periods

    def _multisine_plan(self):
        ex, reader = self.config.excitation, self.reader
        lines = ex.frequencies
        if lines is None:  # after the probe (probe_multisine)
            c_rough = self.c_plan if self.c_plan is not None and self.c_plan < SLOW_C else 1e-3
            stepped = choose_frequencies(self.params, self.op, self.k_static.value, c_rough)
            lines = spread_lines(math.sqrt(stepped[0] * stepped[-1]), *ADAPTIVE_RANGE)
            reader.planned = reader.elapsed + multisine_duration(self.config, lines)
        reader.status("excitation", "exciting " + ", ".join(f"{w:g}" for w in lines)
                      + " rad/s at once (multisine)")
        yield tuple(float(w) for w in lines), ex.periods

    def excite_multisine(self, omegas: tuple[float, ...], periods: int) -> MeasurementResult:
        """Excite every line at once, wait out the transient, acquire, analyse every line.

        The multisine's peak is ``amplitude`` times the offset (tau2 stays one-sided); the
        wait is SETTLE_TIME_CONSTANTS of the slowest time constant (at most
        ``max_settle_periods`` fundamental periods); ``periods`` periods of the fundamental
        are then acquired and demodulated together.
        """
        ex, op, reader, params = self.config.excitation, self.op, self.reader, self.params
        drive, offset = self._drive_offset()
        signal = design_multisine(omegas, ex.amplitude * abs(offset))
        self.gripper.drive(Drive(drive, offset=offset, lines=signal.lines))
        c_guess = SLOW_C if self.c_plan is None else self.c_plan
        damping = self.latest.damping if self.latest is not None else None
        if damping is not None and math.isfinite(damping.value) and damping.value > 0:
            c_guess = min(SLOW_C, 2 * damping.value + 3 * damping.std)
        tau_slow = slowest_time_constant(params, op, self.k_static.value, c_guess)
        # The transient needs time, not whole periods: the block that follows is whole wherever
        # it starts. At least one sample, at most max_settle_periods fundamental periods.
        wait = min(SETTLE_TIME_CONSTANTS * tau_slow, ex.max_settle_periods * signal.period)
        settle = max(1, math.ceil(wait / signal.period))  # as reported: periods begun
        period_n = signal.period * reader.rate_hz
        reader.read(max(1, int(math.ceil(wait * reader.rate_hz))))
        block = reader.read(int(round(periods * period_n)))
        fdatas = analysis.analyse_multisine(params, op, block, signal.omegas, ex.mode,
                                            self.k_static.value, settle_periods=settle,
                                            readout=self.gripper.info.readout,
                                            noise=self._noise())
        for fdata in fdatas:  # in increasing frequency, as the stepped sine's
            reader.emit(FrequencyEstimate(len(self.measured), fdata.result, converged=True))
            self.measured.append(fdata)
        self.latest = analysis.analyse_measurement(params, self.k_static, op, self.measured,
                                                   grip=self.grip, geometry=self.config.geometry)
        reader.emit(ResultReady(self.latest, final=False))
        return self.latest

    def acquire_to_target(self) -> MeasurementResult:
        """3'. (target) An information-weighted multisine, acquired until the target is met.

        The design (:func:`~instrument.measurement.target.informative_multisine`) is made at
        the static k and the probe's c, with the probe's noise; after the transient wait the
        record grows stage by stage (whole fundamental periods) and is re-analysed whole;
        :func:`~instrument.measurement.target.next_stage` decides on the Fisher-predicted
        std at the current estimate, the pilot's inefficiency frozen (docs/estimation.md).
        A creeping grip (jaw 2 held in position) plays the design's line shares on theta2's
        reference and is analysed with the position loop's noise model, as the fixed
        multisine; the bound then uses the torque amplitudes the lines measured. Without a
        positive finite value of the quantity to aim at, or with no period left after the
        transient, the measurement ends before the excitation and the outcome says why.
        """
        cfg, op, reader, params = self.config, self.op, self.reader, self.params
        target, ex = cfg.target, cfg.excitation
        quantity = target.quantity
        k0 = self.k_static.value
        c0 = self.c_probe if self.c_probe is not None else 1e-3
        noise = _noise_floor(self.noise_plan)
        value0 = k0 if quantity == "stiffness" else c0
        target_var = (target.relative_std * value0) ** 2
        if not (math.isfinite(value0) and value0 > 0 and target_var > 0):  # nothing to aim at
            return self._end_before_excitation(
                [], [], f"the static block gave {quantity} = {value0:.3g}, not a positive value "
                "to aim a relative std at: ended before the excitation")
        # A fluid's relaxed grip holds no force: its static k is about 0 (either sign), and
        # the linearized model is designed at LEAST_K instead.
        k_design = k0 if math.isfinite(k0) and k0 > LEAST_K else LEAST_K
        try:
            design = informative_multisine(
                params, k_design, c0, op.tau2, ex.amplitude * abs(op.tau2), quantity,
                target_var, noise, self.rate, self.grip.n,
                lines=ex.frequencies)
        except (ValueError, np.linalg.LinAlgError) as exc:  # no design: said, not raised
            return self._end_before_excitation(
                [], [], f"no excitation could be designed at k = {k_design:.3g} N/m, c = "
                f"{c0:.3g} N s/m ({exc}): ended before the excitation")
        signal = design.signal
        reader.status("excitation", "exciting " + ", ".join(f"{w:g}" for w in signal.omegas)
                      + f" rad/s at once until std({quantity})/{quantity} <= "
                      f"{target.relative_std:g} (information-weighted multisine)")
        tau_slow = slowest_time_constant(params, op, k0, self.c_plan or SLOW_C)
        wait = min(SETTLE_TIME_CONSTANTS * tau_slow, ex.max_settle_periods * signal.period)
        settle = max(1, math.ceil(wait / signal.period))
        if target.time_limit - reader.elapsed < wait + signal.period:  # not one period fits
            return self._end_before_excitation(
                signal.omegas, signal.amplitudes,
                f"stopped at the time limit of {target.time_limit:g} s before the excitation: "
                f"the grip, probe and static block took {reader.elapsed:.3g} s, the transient "
                f"and one period need {wait + signal.period:.3g} s more")
        drive, offset = self._drive_offset()
        played = signal if drive == "torque" else design_multisine(  # the same shares on theta2
            signal.omegas, ex.amplitude * abs(offset), weights=signal.amplitudes)
        self.gripper.drive(Drive(drive, offset=offset, lines=played.lines))
        reader.read(max(1, int(math.ceil(wait * reader.rate_hz))))
        decision = first_stage(design.seconds, signal.period, target.time_limit - reader.elapsed)
        if decision.periods == 0:  # the transient took what the time limit left
            return self._end_before_excitation(
                signal.omegas, signal.amplitudes,
                f"stopped at the time limit of {target.time_limit:g} s before the excitation "
                f"was acquired: after the transient wait ({reader.elapsed:.3g} s) not one "
                f"period of {signal.period:.3g} s fits")
        reader.planned = min(target.time_limit, reader.elapsed + design.seconds * 1.2)
        period, period_n = signal.period, signal.period * reader.rate_hz
        blocks: list[SampleBlock] = []
        periods = stages = 0
        eta = predicted = math.nan
        while decision.periods > 0:
            periods += decision.periods
            stages += 1
            have = sum(len(b) for b in blocks)
            blocks.append(reader.read(int(round(periods * period_n)) - have))
            record = SampleBlock.concatenate(blocks)
            self.measured = analysis.analyse_multisine(
                params, op, record, signal.omegas, "torque", k0, settle_periods=settle,
                readout=self.gripper.info.readout, noise=self._noise())
            self.latest = analysis.analyse_measurement(params, self.k_static, op, self.measured,
                                                       grip=self.grip, geometry=cfg.geometry)
            reader.emit(ResultReady(self.latest, final=False))
            est = self.latest.stiffness if quantity == "stiffness" else self.latest.damping
            k_fit, c_now = self.latest.stiffness.value, c0
            if self.latest.damping is not None and self.latest.damping.resolved \
                    and self.latest.damping.value > 0:
                c_now = self.latest.damping.value
            k_now = k_fit if math.isfinite(k_fit) and k_fit > LEAST_K else k_design  # the bound's
            seconds = periods * period
            bound = math.sqrt(quantity_variance(
                params, k_now, c_now, op.tau2, signal.omegas, [fd.eps for fd in self.measured],
                seconds, _noise_floor(noise_from_lines(self.measured)), self.rate, self.grip.n,
                quantity))
            if math.isnan(eta):  # the pilot's inefficiency, frozen from here on
                ratio = est.std / bound if est is not None and est.resolved else 1.0
                eta = min(max(ratio, 1.0), ETA_MAX)
            predicted = eta * bound
            value = c_now if quantity == "damping" else (
                k_fit if math.isfinite(k_fit) and k_fit > 0 else value0)  # what the target is of
            # The rule decides on the prediction; a reported std above it (an inefficiency
            # beyond ETA_MAX: the prediction is known wrong there) also asks for more data.
            reported = est.std if est is not None and est.resolved else math.nan
            deciding = reported if reported > predicted else predicted
            decision = next_stage(seconds, deciding, target.relative_std * value, period,
                                  target.time_limit - reader.elapsed)
        for index, fdata in enumerate(self.measured):
            reader.emit(FrequencyEstimate(index, fdata.result, converged=True))
        note = ("the predicted std met the target" if decision.reason == "met" else
                f"stopped at the time limit of {target.time_limit:g} s: the design predicted "
                f"{design.seconds:.3g} s of data for the target, the record reached "
                f"{reported / value:.3g} of {quantity} after {seconds:.3g} s")
        self.target_outcome = TargetOutcome(
            quantity, target.relative_std, target.time_limit, math.nan, predicted / value,
            False, stages, list(signal.omegas), [fd.eps for fd in self.measured], note)
        return self.latest

    def _end_before_excitation(self, omegas, amplitudes, note: str) -> MeasurementResult:
        """(target) The result of the grip and static block alone, the outcome saying why."""
        cfg, target = self.config, self.config.target
        self.latest = analysis.analyse_measurement(self.params, self.k_static, self.op, [],
                                                   grip=self.grip, geometry=cfg.geometry)
        self.target_outcome = TargetOutcome(
            target.quantity, target.relative_std, target.time_limit, math.nan, math.nan, False,
            0, list(omegas), list(amplitudes), note)
        return self.latest

    def excite(self, omega: float, periods: int) -> MeasurementResult:
        """Excite at omega, wait for the steady state, acquire ``periods`` periods, analyse.

        Returns the analysis of every frequency so far, this one included.
        """
        ex, op, reader, params = self.config.excitation, self.op, self.reader, self.params
        drive, offset = self._drive_offset()
        self.gripper.drive(Drive(drive, offset=offset, amplitude=ex.amplitude * abs(offset),
                                 omega=omega))
        index = len(self.measured)
        c_guess = SLOW_C
        damping = self.latest.damping if self.latest is not None else None
        if damping is not None and math.isfinite(damping.value) and damping.value > 0:
            c_guess = min(SLOW_C, 2 * damping.value + 3 * damping.std)
        tau_slow = slowest_time_constant(params, op, self.k_static.value, c_guess)
        least = math.ceil(SETTLE_TIME_CONSTANTS * tau_slow * omega / (2 * math.pi))
        settled = settle_excitation(reader, params, op, omega, self.k_static.value, self.config,
                                    index, least)
        # ceil: a block one sample short of its periods would hold less than one period.
        block = reader.read(int(math.ceil(periods * 2 * math.pi / omega * reader.rate_hz)))
        fdata = analysis.analyse_frequency(params, op, block, omega, ex.mode,
                                           self.k_static.value, settle_periods=settled,
                                           readout=self.gripper.info.readout,
                                           noise=self._noise())
        reader.emit(FrequencyEstimate(index, fdata.result, converged=True))
        self.measured.append(fdata)
        known = self.latest.spectrum if self.latest is not None else ()  # the earlier points
        self.latest = analysis.analyse_measurement(params, self.k_static, op, self.measured,
                                                   grip=self.grip, geometry=self.config.geometry,
                                                   known_spectrum=known)
        reader.emit(ResultReady(self.latest, final=False))
        return self.latest

    def grip_creeps(self) -> bool:
        """The grip crept: jaw 2 was put on the position drive, or the static block still flows."""
        grip = self.grip
        return self.creeping or (grip is not None and grip.creep_sigma > analysis.CREEP_SIGMA)

    def equilibrium_stiffness(self) -> tuple[float, float] | None:
        """The static k (value, std) [N/m] if the grip reached an equilibrium, else None."""
        k = self.k_static
        if k is None or not k.resolved or k.value <= 0:
            return None
        if self.grip_creeps():
            return None  # still creeping: no equilibrium stiffness was measured
        return (k.value, k.std)

    def finish(self) -> MeasurementResult:
        """4. Analysis: every frequency is in the last partial analysis, the final one."""
        self.gripper.stop()
        reader = self.reader
        device_seconds = reader.elapsed  # from the grip to the last sample
        reader.status("analysis", "estimating k and c, fitting the sample models")
        result = with_model_fits(self.latest, static=self.equilibrium_stiffness(),
                                 models=self.config.fit_models)
        result = analysis.with_crb(result, self.params, self.config, self.measured, self.grip,
                                   self.rate)
        if self.grip is not None and self.measured:  # the uncertainty budget (GUM)
            recorded = Recorded(self.params, self.grip, tuple(self.measured), self.grip_creeps(),
                                self.config.fit_models)
            result = with_budget(result, recorded, device_inputs(self.gripper.info))
        result = dataclasses.replace(result, device_seconds=device_seconds)
        if self.target_outcome is not None:
            est = result.stiffness if self.target_outcome.quantity == "stiffness" else result.damping
            reached = (est.std / abs(est.value) if est is not None and est.resolved
                       and abs(est.value) > 0 else math.inf)
            result = dataclasses.replace(result, target=dataclasses.replace(
                self.target_outcome, reached=reached,
                met=bool(reached <= self.target_outcome.relative_std)))
        self.latest = result
        reader.emit(ResultReady(result, final=True))
        reader.elapsed = reader.planned
        reader.emit(Status("done", 1.0, "measurement complete"))
        return result
