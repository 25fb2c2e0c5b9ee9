"""The instrument's web layer: REST and WebSocket API, storage, live 3D view."""
