# The MEMS tweezers instrument server, on the simulated gripper by default.
#
#   docker build -t mems-tweezers .
#   docker run -d --name tweezers -p 8000:8000 -p 8080:8080 \
#       -e TWEEZERS_TOKEN=change-me -v tweezers-data:/data mems-tweezers
#
# The server binds 0.0.0.0 inside the container, so it refuses to start without a token
# (TWEEZERS_TOKEN); every mutating request and every WebSocket must then carry it. The
# session store (SQLite, WAL mode) and numba's compiled-code cache live on the /data volume.
# Ports: TWEEZERS_PORT (8000: REST, WebSocket streams, the page) and TWEEZERS_VIEWER_PORT
# (8080: the live 3D view). A hardware gripper is reached with -e TWEEZERS_BACKEND=hardware
# -e TWEEZERS_HARDWARE_ADDRESS=host:port.

# ---- build: the wheel, from a clean copy of the sources ------------------------------------
FROM python:3.11-slim AS build

# SOURCE_DATE_EPOCH: the wheel's file times are fixed, so the same sources give the same
# wheel, and the final stage's layers after it stay cached.
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    SOURCE_DATE_EPOCH=315532800

WORKDIR /src
# The build requirements and the run-time dependencies, read from pyproject.toml alone: this
# layer and the final stage's dependency layer are rebuilt only when pyproject.toml changes.
COPY pyproject.toml ./
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb')); \
open('/build-requirements.txt', 'w').write('\n'.join(p['build-system']['requires']) + '\n'); \
open('/requirements.txt', 'w').write('\n'.join(p['project']['dependencies']) + '\n')" \
    && python -m venv /opt/build \
    && /opt/build/bin/pip install -r /build-requirements.txt
COPY README.md ./
COPY instrument ./instrument
COPY server ./server
COPY web ./web
# No build/ nor *.egg-info comes in (.dockerignore), so the wheel holds exactly these files.
RUN test ! -e build && test -s instrument/__init__.py \
    && /opt/build/bin/pip wheel --no-deps --no-build-isolation --wheel-dir /dist . \
    && ls -l /dist

# ---- runtime: a venv with the dependencies, then the wheel -------------------------------
# The image's settings come first: each step after the large dependency layer costs a copy of
# it on some storage drivers (vfs), so only the wheel's install and its check follow it.
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PATH="/opt/venv/bin:$PATH" \
    PYTHONUNBUFFERED=1 \
    TWEEZERS_HOST=0.0.0.0 \
    TWEEZERS_PORT=8000 \
    TWEEZERS_VIEWER_PORT=8080 \
    TWEEZERS_DATABASE=/data/tweezers.sqlite3 \
    NUMBA_CACHE_DIR=/data/numba-cache \
    MPLCONFIGDIR=/tmp/matplotlib

# 8000: REST API, WebSocket streams and the page; 8080: the live 3D view (viser).
EXPOSE 8000 8080

# Healthy once /api/health answers 200: the store answers, the backend is ready and the
# simulator is compiled (the first start compiles it; later starts reuse /data's cache).
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request; url = 'http://127.0.0.1:%s/api/health' % os.environ.get('TWEEZERS_PORT', '8000'); sys.exit(0 if urllib.request.urlopen(url, timeout=4).status == 200 else 1)"]

# No token here on purpose: without TWEEZERS_TOKEN the server refuses to bind 0.0.0.0.
CMD ["tweezers", "serve"]

RUN groupadd --system tweezers \
    && useradd --system --gid tweezers --home-dir /home/tweezers --create-home tweezers \
    && mkdir -p /data \
    && chown tweezers:tweezers /data
WORKDIR /home/tweezers
VOLUME ["/data"]

# Dependencies in their own layer (cached while pyproject.toml does not change).
COPY --from=build /requirements.txt /tmp/requirements.txt
# uv (from PyPI) installs them in a fraction of pip's time; it is removed afterwards.
RUN python -m venv /opt/venv \
    && /opt/venv/bin/pip install 'uv>=0.13' \
    && /opt/venv/bin/uv pip install --no-cache --compile-bytecode --system-certs \
       --python /opt/venv/bin/python \
       -r /tmp/requirements.txt \
    && /opt/venv/bin/pip uninstall -y uv \
    && rm /tmp/requirements.txt

# The package itself: only the wheel is installed, never the source tree. Then the installed
# package, imported from outside any source tree: the real modules (not empty placeholders),
# the page's files, and the app factory building the app with its routes.
COPY --from=build /dist/ /tmp/dist/
RUN /opt/venv/bin/pip install --no-deps /tmp/dist/*.whl \
    && /opt/venv/bin/pip check \
    && rm -rf /tmp/dist \
    && cd / && TWEEZERS_HOST=127.0.0.1 NUMBA_CACHE_DIR=/tmp/numba-check \
       python -W ignore::DeprecationWarning -c "\
import instrument, server, web; \
from fastapi.testclient import TestClient; \
from server.main import create_app, web_directory; \
from server.settings import Settings; \
assert instrument.__version__, 'instrument.__version__ missing'; \
assert all(m.__file__.startswith('/opt/venv/') for m in (instrument, server, web)), 'not the installed package'; \
assert (web_directory() / 'index.html').is_file(), 'web/index.html missing from the wheel'; \
app = create_app(Settings(host='127.0.0.1', database='/tmp/check.sqlite3', viewer=False)); \
client = TestClient(app); \
assert client.get('/openapi.json').json()['info']['version'] == instrument.__version__; \
assert 'MEMS' in client.get('/').text, 'the page is not served'; \
print('installed mems-tweezers', instrument.__version__, 'from', instrument.__file__)" \
    && rm -rf /tmp/check.sqlite3* /tmp/matplotlib /tmp/numba-check

USER tweezers
