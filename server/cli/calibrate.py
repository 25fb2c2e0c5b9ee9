"""``tweezers calibrate``: self-calibrate the server's gripper and print what it found.

Starts ``POST /api/calibrations`` on a running server (the gripper must be empty), follows
it to its end and prints k2 = k4, c2 = c4, K_T and the inertia with their uncertainties,
each beside the nominal value and its distance from it; a calibration that disagrees with
the nominal device beyond its tolerances is flagged. ``--list`` prints the stored ones.
Exit status 0 when completed, 1 when it failed (e.g. a sample between the jaws), 2 on a
usage or connection error.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

__all__ = ["register", "run", "format_calibration"]

POLL = 0.2  # [s] between two status requests
ROWS = (  # result field, label, unit
    ("hinge_stiffness", "k2 = k4", "N m/rad"),
    ("damping", "c2 = c4", "N m s/rad"),
    ("torque_constant", "K_T", "N m/V^2"),
    ("inertia", "I2 = I4", "kg m^2"),
)


def register(subparsers) -> None:
    """Add the ``calibrate`` subcommand."""
    p = subparsers.add_parser(
        "calibrate", help="self-calibrate the server's (empty) gripper",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--url", default="http://127.0.0.1:8000", help="the server's URL")
    p.add_argument("--token", default=None, help="the server's token (default: $TWEEZERS_TOKEN)")
    p.add_argument("--seed", type=int, default=None, help="seed of the simulated noise")
    p.add_argument("--timeout", type=float, default=300.0, help="give up after this many s")
    p.add_argument("--list", action="store_true", help="list the stored calibrations instead")
    p.add_argument("--json", action="store_true", help="print the calibration as JSON")
    p.set_defaults(func=run)


def format_calibration(cal: dict) -> str:
    """A calibration as text: one line per parameter, then the flag and notes."""
    lines = [f"calibration {cal['id']} of {cal['device']} (version {cal['version']}): "
             f"{cal['status']}"]
    if cal.get("error"):
        lines.append(f"  {cal['error']}")
    res = cal.get("result") or {}
    for field, label, unit in ROWS:
        if field in res and res[field] is not None:
            std = res.get(f"{field}_std")
            z = res.get("z", {}).get(field)
            extra = "" if z is None else f"   ({z:+.1f} combined std from nominal)"
            lines.append(f"  {label:8s} = {res[field]:.6g} +- {std:.2g} {unit}{extra}")
    if res:
        lines.append(f"  resonance {res['resonance']:.1f} rad/s, Q = {res['quality']:.1f}")
        lines.append("  FLAGGED: " + "; ".join(res.get("notes", [])) if cal.get("flagged")
                     else "  within the nominal device's tolerances")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import httpx  # here: the other commands start without it

    token = args.token or os.environ.get("TWEEZERS_TOKEN")
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    if not (math.isfinite(args.timeout) and 0 < args.timeout <= 86_400):
        raise ValueError(f"--timeout must be in (0, 86400] s, got {args.timeout}")
    try:
        with httpx.Client(base_url=args.url, headers=headers, timeout=10.0) as client:
            if args.list:
                page = _checked(client.get("/api/calibrations"))
                for cal in page["items"]:
                    print(f"{cal['id']}  {cal['device']:24s} v{cal['version']:<3d} "
                          f"{cal['status']:10s} {cal['created_at']}"
                          + ("  FLAGGED" if cal["flagged"] else ""))
                return 0
            body = {} if args.seed is None else {"seed": args.seed}
            cal = _checked(client.post("/api/calibrations", json=body))
            deadline = time.monotonic() + args.timeout
            while cal["status"] == "running":
                if time.monotonic() > deadline:
                    raise ValueError(f"calibration {cal['id']} still running after "
                                     f"{args.timeout:g} s")
                time.sleep(POLL)
                cal = _checked(client.get(f"/api/calibrations/{cal['id']}"))
    except httpx.TransportError as exc:
        raise ValueError(f"cannot reach {args.url}: {exc}") from None
    print(json.dumps(cal, indent=2) if args.json else format_calibration(cal))
    return 0 if cal["status"] == "completed" else 1


def _checked(response) -> dict:
    if response.status_code >= 400:
        try:
            detail = response.json().get("detail")
        except ValueError:
            detail = response.text
        print(f"error: HTTP {response.status_code}: {detail}", file=sys.stderr)
        raise SystemExit(2)
    return response.json()
