"""Frequency-response maps: the vectorised evaluator against python-control, side by side.

The candidate is :func:`instrument.linearization.frequency_response_map` on a full grid of
(k, c, omega) points, returning W21 = theta4/tau2 and H = theta4/theta2 at every point. The
baseline is python-control evaluating the same two transfer functions system by system: for
each (k, c) of a random subsample it builds the ``TransferFunction`` objects with
:func:`instrument.linearization.transfer_functions` and evaluates them with
``control.frequency_response`` over all the omegas of the grid. Both use the same grip points
(the equilibrium under -2e-9 N m for each k, solved once, not timed).

Two grids of 1e6 points each, because python-control's cost is per system and is amortised
over the omegas of that system:

- ``sweep``: 100 k x 100 c x 100 omega (Figs. 13, 15, 17 for every k);
- ``kc-map``: 1000 k x 1000 c at omega = 10 rad/s (Figs. 14, 16, 18 at high resolution).

Prints, for each grid, the points per second of both, their ratio, and the largest relative
difference of W21 and H between the two on the subsample.

    python bench/maps.py [--pairs 40] [--repeat 3]
"""

from __future__ import annotations

import argparse
import time

import control
import numpy as np

from instrument.equilibrium import OperatingPoint, equilibrium_for_torque
from instrument.linearization import frequency_response_map, transfer_functions
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt

TAU_GRIP = -2e-9  # [N m]


def grids():
    """The two benchmark grids: name -> (k [N/m], c [N s/m], omega [rad/s]), log spaced."""
    return {
        "sweep": (np.geomspace(1e-3, 1.0, 100), np.geomspace(1e-4, 1e-1, 100),
                  np.geomspace(0.1, 1e4, 100)),
        "kc-map": (np.geomspace(1e-3, 1.0, 1000), np.geomspace(1e-4, 1e-1, 1000),
                   np.array([10.0])),
    }


def grip_points(ks):
    ops = [equilibrium_for_torque(DEFAULT_GRIPPER, KelvinVoigt(float(k), 0.0), TAU_GRIP)
           for k in ks]
    return ops, np.array([o.theta2 for o in ops]), np.array([o.theta4 for o in ops])


def candidate(ks, cs, omegas, th2, th4):
    """W21 and H on the whole grid, shape (len(ks), len(cs), len(omegas))."""
    return frequency_response_map(
        DEFAULT_GRIPPER, ks[:, None, None], cs[None, :, None], omegas[None, None, :],
        th2[:, None, None], th4[:, None, None],
    )


def baseline(pairs, ks, cs, omegas, ops: list[OperatingPoint]):
    """python-control, one (k, c) system at a time: arrays (len(pairs), len(omegas))."""
    w_out = np.empty((len(pairs), len(omegas)), complex)
    h_out = np.empty_like(w_out)
    for row, (i, j) in enumerate(pairs):
        sample = KelvinVoigt(float(ks[i]), float(cs[j]))
        tf_w, tf_h = transfer_functions(DEFAULT_GRIPPER, sample, ops[i])
        w_out[row] = control.frequency_response(tf_w, omegas).complex
        h_out[row] = control.frequency_response(tf_h, omegas).complex
    return w_out, h_out


def run_grid(name, ks, cs, omegas, *, pairs: int, repeat: int, rng) -> None:
    """Time both evaluators on one grid and print the comparison."""
    ops, th2, th4 = grip_points(ks)
    points = ks.size * cs.size * omegas.size

    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        w_map, h_map = candidate(ks, cs, omegas, th2, th4)
        best = min(best, time.perf_counter() - t0)

    sub = np.stack([rng.integers(0, ks.size, pairs), rng.integers(0, cs.size, pairs)], axis=1)
    t0 = time.perf_counter()
    w_ref, h_ref = baseline(sub, ks, cs, omegas, ops)
    base_wall = time.perf_counter() - t0
    base_points = len(sub) * omegas.size

    w_sub = w_map[sub[:, 0], sub[:, 1]]
    h_sub = h_map[sub[:, 0], sub[:, 1]]
    err_w = np.max(np.abs(w_sub - w_ref) / np.abs(w_ref))
    err_h = np.max(np.abs(h_sub - h_ref) / np.abs(h_ref))

    cand_rate, base_rate = points / best, base_points / base_wall
    print(f"[{name}] {ks.size} k x {cs.size} c x {omegas.size} omega = {points:.3g} points "
          f"(W21 and H at each)")
    print(f"  candidate  frequency_response_map : {best * 1e3:9.1f} ms  {cand_rate:11.4g} points/s")
    print(f"  baseline   python-control per TF  : {base_wall * 1e3:9.1f} ms  {base_rate:11.4g} "
          f"points/s  ({len(sub)} systems x {omegas.size} omega)")
    print(f"  ratio candidate/baseline          : {cand_rate / base_rate:11.4g} x")
    print(f"  max relative difference on the subsample: W21 {err_w:.2e}, H {err_h:.2e}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=40, help="(k, c) systems for python-control")
    ap.add_argument("--repeat", type=int, default=3, help="candidate runs (best is kept)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the subsample")
    ap.add_argument("--grid", choices=["sweep", "kc-map", "both"], default="both")
    args = ap.parse_args(argv)
    if args.pairs < 1 or args.repeat < 1:
        ap.error("--pairs and --repeat must be >= 1")
    rng = np.random.default_rng(args.seed)
    for name, (ks, cs, omegas) in grids().items():
        if args.grid in (name, "both"):
            run_grid(name, ks, cs, omegas, pairs=args.pairs, repeat=args.repeat, rng=rng)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
