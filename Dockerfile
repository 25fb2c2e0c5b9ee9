# The MEMS tweezers instrument server, on the simulated gripper by default.
#
#   docker build -t mems-tweezers .
#   docker run --rm -p 8000:8000 -p 8080:8080 -e TWEEZERS_TOKEN=change-me \
#       -v tweezers-data:/data mems-tweezers
#
# The server binds 0.0.0.0 inside the container, so it refuses to start without a token
# (TWEEZERS_TOKEN); every mutating request and every WebSocket must then carry it. The
# session store (SQLite, WAL mode) lives on the /data volume. A hardware gripper is reached
# with -e TWEEZERS_BACKEND=hardware -e TWEEZERS_HARDWARE_ADDRESS=host:port.

# ---- build: install the package (non-editable) and its dependencies into a venv ----------
FROM python:3.11-slim AS build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1

RUN python -m venv /opt/venv
WORKDIR /src
# Dependencies first, so that editing the code does not reinstall them.
COPY pyproject.toml README.md ./
RUN mkdir -p instrument server web \
    && touch instrument/__init__.py server/__init__.py web/__init__.py \
    && /opt/venv/bin/pip install . \
    && /opt/venv/bin/pip uninstall -y mems-tweezers
COPY instrument ./instrument
COPY server ./server
COPY web ./web
RUN /opt/venv/bin/pip install --no-deps . \
    && /opt/venv/bin/python -c "import instrument, server.main"

# ---- runtime: the venv only, run by an unprivileged user ---------------------------------
FROM python:3.11-slim

RUN groupadd --system tweezers \
    && useradd --system --gid tweezers --home-dir /home/tweezers --create-home tweezers \
    && mkdir -p /data \
    && chown tweezers:tweezers /data

COPY --from=build /opt/venv /opt/venv

ENV PATH="/opt/venv/bin:$PATH" \
    PYTHONUNBUFFERED=1 \
    TWEEZERS_HOST=0.0.0.0 \
    TWEEZERS_PORT=8000 \
    TWEEZERS_VIEWER_PORT=8080 \
    TWEEZERS_DATABASE=/data/tweezers.sqlite3 \
    NUMBA_CACHE_DIR=/data/numba-cache \
    MPLCONFIGDIR=/tmp/matplotlib

USER tweezers
WORKDIR /home/tweezers
VOLUME ["/data"]

# 8000: REST API, WebSocket streams and the page; 8080: the live 3D view (viser).
EXPOSE 8000 8080

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request; url = 'http://127.0.0.1:%s/api/health' % os.environ.get('TWEEZERS_PORT', '8000'); sys.exit(0 if urllib.request.urlopen(url, timeout=4).status == 200 else 1)"]

# No token here on purpose: without TWEEZERS_TOKEN the server refuses to bind 0.0.0.0.
CMD ["tweezers", "serve", "--host", "0.0.0.0"]
