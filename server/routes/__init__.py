"""The API's routers, one per resource."""

from . import device, health, model, sessions

__all__ = ["device", "health", "model", "sessions", "API_ROUTERS"]

API_ROUTERS = (sessions.router, model.router, device.router, health.router)
