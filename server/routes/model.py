"""``/api/model``: the gripper's model, for planning a measurement and checking one.

Steady state of the grip (paper, Eqs. 17-18) and the linearized frequency response at that
grip (Eqs. 41-42), from :mod:`instrument.equilibrium` and :mod:`instrument.linearization`,
for the gripper of the backend in use (a hardware device's own parameters; 503 if it cannot
tell them).
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, Query
from fastapi.exceptions import RequestValidationError

from instrument.equilibrium import OperatingPoint, equilibrium_for_theta4, equilibrium_for_torque
from instrument.linearization import coefficients, theta_ratio, w21
from instrument.params import GripperParams, KelvinVoigt

from ..schemas import FrequencyResponsePublic, SteadyStatePublic
from .device import device_params

__all__ = ["router"]

router = APIRouter(prefix="/api/model", tags=["model"])

# At most this many frequencies a request: 200 values of up to 32 characters keep the query
# string well below the HTTP layer's 16 kB limit on a request head (which answers a bare 400).
MAX_OMEGAS = 200
_K = Query(gt=0, le=1e3, allow_inf_nan=False, description="Sample stiffness [N/m]")
_C = Query(ge=0, le=1e3, allow_inf_nan=False, description="Sample damping [N s/m]")
_TAU2 = Query(lt=0, ge=-1e-6, allow_inf_nan=False, description="Grip torque [N m], < 0")
_THETA4 = Query(lt=0, ge=-0.05, allow_inf_nan=False,
                description="Grip angle theta4 [rad] held by the regulator, instead of tau2")
_BAD_INPUT = {422: {"description": "Non-physical input (the field is named in loc)"},
              503: {"description": "The hardware device cannot tell its gripper's parameters"}}
ParamsDep = Annotated[GripperParams, Depends(device_params)]


def _invalid(loc: tuple[str, ...], msg: str) -> RequestValidationError:
    return RequestValidationError([{"loc": loc, "msg": msg, "type": "value_error"}])


def _grip(params: GripperParams, k: float, c: float, tau2: float | None,
          theta4: float | None) -> OperatingPoint:
    if (tau2 is None) == (theta4 is None):
        raise _invalid(("query", "tau2"), "give exactly one of tau2 [N m] or theta4 [rad]")
    sample = KelvinVoigt(k, c)
    try:
        if tau2 is not None:
            return equilibrium_for_torque(params, sample, tau2)  # Eqs. 17-18
        return equilibrium_for_theta4(params, sample, theta4)  # Eqs. 17-18
    except ValueError as exc:
        raise _invalid(("query", "tau2" if tau2 is not None else "theta4"), str(exc)) from None


@router.get("/steady-state", response_model=SteadyStatePublic, responses=_BAD_INPUT)
async def steady_state(
    params: ParamsDep,
    k: Annotated[float, _K],
    tau2: Annotated[float | None, _TAU2] = None,
    theta4: Annotated[float | None, _THETA4] = None,
):
    """The grip point reached with torque ``tau2`` (or holding ``theta4``), tau4 = 0."""
    return _grip(params, k, 0.0, tau2, theta4).to_dict()


@router.get("/frequency-response", response_model=list[FrequencyResponsePublic],
            responses=_BAD_INPUT)
async def frequency_response(
    params: ParamsDep,
    k: Annotated[float, _K],
    c: Annotated[float, _C],
    omega: Annotated[list[float], Query(
        min_length=1, max_length=MAX_OMEGAS,
        description=f"Frequencies [rad/s], repeated (at most {MAX_OMEGAS})")],
    tau2: Annotated[float | None, _TAU2] = None,
    theta4: Annotated[float | None, _THETA4] = None,
):
    """W21 = theta4/tau2 [rad/(N m)] and H = theta4/theta2 [-] of the linearized model."""
    w = np.asarray(omega, dtype=float)
    bad = np.flatnonzero(~np.isfinite(w) | (w <= 0) | (w > 1e7))
    if len(bad):
        raise _invalid(("query", "omega", int(bad[0])),
                       "omega: every frequency must be finite, > 0 and <= 1e7 rad/s")
    op = _grip(params, k, c, tau2, theta4)
    co = coefficients(params, KelvinVoigt(k, c), op)
    g = w21(co, w)  # Eqs. 41-42
    h = theta_ratio(co, w)  # second row of Eq. 38
    return [
        {"omega": float(wi),
         "theta4_over_tau2": {"magnitude": float(abs(gi)), "phase": float(np.angle(gi))},
         "theta4_over_theta2": {"magnitude": float(abs(hi)), "phase": float(np.angle(hi))}}
        for wi, gi, hi in zip(w, g, h, strict=True)
    ]
