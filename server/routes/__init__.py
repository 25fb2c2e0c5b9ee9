"""The API's routers, one per resource."""

from . import calibrations, device, health, model, sessions

__all__ = ["calibrations", "device", "health", "model", "sessions", "API_ROUTERS"]

API_ROUTERS = (sessions.router, calibrations.router, model.router, device.router, health.router)
