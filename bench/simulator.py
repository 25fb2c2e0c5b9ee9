"""Closed-loop simulator speed and accuracy against a scipy baseline, side by side.

Both run the same discrete loop at 10 kHz (the PID of ``instrument.controller.pid_step``,
zero-order hold, noise-free ideal converters reading the instantaneous angles): a 0.5 s torque ramp to -2e-9 N m, then the
PID holding theta4 at -4.1e-4 rad with a 10 rad/s reference sine. The candidate is
:class:`instrument.simulator.SimulatedGripper` (numba, exponential Euler); the baseline
integrates the nonlinear plant with scipy ``solve_ivp`` (LSODA, rtol 1e-10) between every
two samples. Prints the real-time factor of both, their ratio and the largest angle
difference over the common window. The candidate's long run is repeated (``--repeat``) and the
fastest run reported: on a shared machine one run's CPU seconds vary by tens of percent with
what else runs (caches, the hypervisor), the fastest is the code's own cost.

    python bench/simulator.py [--seconds 2] [--full 30]
    python bench/simulator.py --arms 10      # a generalized Maxwell body with 10 arms
    python bench/simulator.py --sample "zener:k_inf=0.008,k1=0.012,c1=6e-4"
    python bench/simulator.py --excite torque --omega 300   # a measurement's open-loop line

The sample is Kelvin-Voigt (``--k``, ``--c``) unless ``--sample`` gives any model of
``instrument.samples`` or ``--arms N`` asks for a generalized Maxwell body of k_inf = k and N
arms of 2e-3 N/m with relaxation times log-spaced from 1e-4 to 10 s; its arms are states of
the plant in both the candidate and the baseline. ``--excite torque`` replaces the regulated
phase by what a measurement does: the grip torque held open loop with a sine of 0.2 of it at
``--omega`` (the jaws then move by far more per sample, and the loop re-linearizes often).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from scipy.integrate import solve_ivp

from instrument.controller import pid_step
from instrument.device import Drive, RegulatorSettings
from instrument.dynamics import n_states, plant_vector, rhs
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt
from instrument.samples import GeneralizedMaxwell, parse_sample
from instrument.simulator import SimulatedGripper

RATE = 10_000.0
KI = 2e-5
RAMP = 0.5
TAU_GRIP = -2e-9
REF, REF_AMP, REF_OMEGA = -4.1e-4, 2e-5, 10.0


EXCITE = {"mode": "regulate", "omega": REF_OMEGA}


def second_drive():
    """The drive after the ramp: the regulated reference sine, or the open-loop torque line."""
    if EXCITE["mode"] == "torque":
        return Drive("torque", offset=TAU_GRIP, amplitude=0.2 * abs(TAU_GRIP),
                     omega=EXCITE["omega"])
    return Drive("regulate", offset=REF, amplitude=REF_AMP, omega=REF_OMEGA)


def candidate(seconds: float, sample):
    sim = SimulatedGripper(sample, noise=None, rate_hz=RATE, readout="instantaneous")
    sim.configure(RegulatorSettings(ki=KI))
    sim.drive(Drive("torque", offset=TAU_GRIP, ramp=RAMP))
    sim.read(10)  # compile outside the timing (numba caches it on disk after the first run)
    sim = SimulatedGripper(sample, noise=None, rate_hz=RATE, readout="instantaneous")
    sim.configure(RegulatorSettings(ki=KI))
    t0, c0 = time.perf_counter(), time.process_time()
    sim.drive(Drive("torque", offset=TAU_GRIP, ramp=RAMP))
    a = sim.read(round(RAMP * RATE))
    sim.drive(second_drive())
    b = sim.read(round((seconds - RAMP) * RATE))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return (wall, cpu), np.concatenate([a.theta2, b.theta2]), np.concatenate([a.theta4, b.theta4])


def baseline(seconds: float, sample):
    p = plant_vector(DEFAULT_GRIPPER, sample)
    h = 1.0 / RATE
    kt = DEFAULT_GRIPPER.comb.torque_constant
    tau_min = -kt * DEFAULT_GRIPPER.limits.max_voltage ** 2
    n = int(round(seconds * RATE))
    x = np.zeros(n_states(p))
    th2, th4 = np.empty(n), np.empty(n)
    integ = dfilt = 0.0
    prev = 0.0
    t_switch = round(RAMP * RATE)
    t0 = time.perf_counter()
    for i in range(n):
        t = i * h
        th2[i], th4[i] = x[0], x[2]
        if i < t_switch:
            tau = TAU_GRIP * t / RAMP
        elif EXCITE["mode"] == "torque":
            tau = min(TAU_GRIP + 0.2 * abs(TAU_GRIP) * math.sin(EXCITE["omega"] * (t - t_switch * h)),
                      0.0)
        else:
            if i == t_switch:
                integ, prev = tau, x[2]  # bumpless transfer, as the device does
            ref = REF + REF_AMP * math.sin(REF_OMEGA * (t - t_switch * h))
            tau, integ, dfilt, _ = pid_step(ref, x[2], integ, dfilt, prev, KI, 0.0, 0.0, 0.0, h,
                                            tau_min)
            prev = x[2]
        v = math.sqrt(-tau / kt)
        u = np.array([-kt * v * v, 0.0])
        sol = solve_ivp(rhs, (t, t + h), x, method="LSODA", args=(u, p), rtol=1e-10,
                        atol=1e-16)
        x = sol.y[:, -1]
    return time.perf_counter() - t0, th2, th4


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=1.5, help="common window [s]")
    ap.add_argument("--full", type=float, default=60.0,
                    help="simulated seconds for the candidate's own real-time factor")
    ap.add_argument("--repeat", type=int, default=3,
                    help="runs of the long run; the fastest (CPU seconds) is reported")
    ap.add_argument("--k", type=float, default=0.01)
    ap.add_argument("--c", type=float, default=0.001)
    ap.add_argument("--sample", help='any sample model, e.g. "power-law:k0=0.01,alpha=0.2"')
    ap.add_argument("--arms", type=int, default=0,
                    help="a generalized Maxwell body with this many arms")
    ap.add_argument("--excite", choices=("regulate", "torque"), default="regulate",
                    help="after the ramp: the regulated reference sine (default) or an "
                         "open-loop torque line")
    ap.add_argument("--omega", type=float, default=300.0,
                    help="the torque line's frequency [rad/s] with --excite torque")
    args = ap.parse_args()
    EXCITE.update(mode=args.excite, omega=args.omega)
    if args.sample:
        sample = parse_sample(args.sample)
    elif args.arms:
        taus = np.geomspace(1e-4, 10.0, args.arms)
        sample = GeneralizedMaxwell(args.k, 0.0, [(2e-3, 2e-3 * tau) for tau in taus])
    else:
        sample = KelvinVoigt(args.k, args.c)
    arms = n_states(plant_vector(DEFAULT_GRIPPER, sample)) - 4

    (wall_c, cpu_c), c2, c4 = candidate(args.seconds, sample)
    c0 = time.process_time()
    wall_b, b2, b4 = baseline(args.seconds, sample)
    cpu_b = time.process_time() - c0
    (wall_full, cpu_full), _, _ = min((candidate(args.full, sample) for _ in range(args.repeat)),
                                      key=lambda run: run[0][1])
    diff = max(np.max(np.abs(c2 - b2)), np.max(np.abs(c4 - b4)))
    print(f"sample {sample}; {arms} Maxwell arm(s); loop at {RATE:.0f} Hz, Ki = {KI}; after "
          f"the ramp: {second_drive()}")
    print("x real time: simulated seconds per wall second, and per CPU second of this process "
          "(the latter\nis what a loaded, shared machine does not change)")
    print(f"{'':28s}{'wall [s]':>10s}{'sim [s]':>10s}{'x real (wall)':>15s}{'x real (CPU)':>14s}")
    for name, wall, cpu, secs in (("baseline solve_ivp LSODA", wall_b, cpu_b, args.seconds),
                                  ("SimulatedGripper (window)", wall_c, cpu_c, args.seconds),
                                  (f"SimulatedGripper (long, {args.repeat}x)", wall_full, cpu_full,
                                   args.full)):
        print(f"{name:28s}{wall:10.4f}{secs:10.2f}{secs / wall:15.1f}{secs / cpu:14.1f}")
    print(f"speed ratio (long run / baseline): {(args.full / wall_full) / (args.seconds / wall_b):.0f}x"
          f" wall, {(args.full / cpu_full) / (args.seconds / cpu_b):.0f}x CPU")
    print(f"largest angle difference over the common {args.seconds:g} s: {diff:.2e} rad")


if __name__ == "__main__":
    main()
