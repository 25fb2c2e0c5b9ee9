"""The API's routers, one per resource."""

from . import calibrations, campaigns, device, health, model, sessions

__all__ = ["calibrations", "campaigns", "device", "health", "model", "sessions", "API_ROUTERS"]

API_ROUTERS = (sessions.router, calibrations.router, campaigns.router, model.router, device.router,
               health.router)
