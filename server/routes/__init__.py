"""The API's routers, one per resource."""

from . import campaigns, device, health, model, sessions

__all__ = ["campaigns", "device", "health", "model", "sessions", "API_ROUTERS"]

API_ROUTERS = (sessions.router, campaigns.router, model.router, device.router, health.router)
