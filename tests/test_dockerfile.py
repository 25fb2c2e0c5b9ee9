"""The Dockerfile's structure: the image installs the wheel it builds, never the source tree.

The image itself is built and run by ``.ci/docker-smoke`` (a Docker engine, a session through
the container, a restart on the volume); these checks read the Dockerfile and .dockerignore
and build the wheel the way the Dockerfile's first stage does, so they run without an engine.
"""

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _stages() -> list[list[str]]:
    """The Dockerfile's instructions (continuation lines joined), split by ``FROM``."""
    lines, current = [], ""
    for raw in (ROOT / "Dockerfile").read_text().splitlines():
        if raw.lstrip().startswith("#") and not current:
            continue
        current += raw.rstrip("\\").strip() + " "
        if not raw.endswith("\\"):
            if current.strip():
                lines.append(current.strip())
            current = ""
    stages: list[list[str]] = []
    for line in lines:
        if line.upper().startswith("FROM "):
            stages.append([])
        stages[-1].append(line)
    return stages


def test_final_stage_installs_only_the_wheel():
    build, final = _stages()[0], _stages()[-1]
    assert any("pip wheel" in line and "--wheel-dir /dist" in line for line in build)
    copies = [line for line in final if line.upper().startswith("COPY")]
    assert copies, "the final stage copies nothing from the build stage"
    for line in copies:  # no source folder nor a venv built from the sources
        assert "--from=build" in line, line
        assert not any(name in line for name in ("instrument", "server", "web", "/opt/venv")), line
    installs = [line for line in final if "pip install" in line and ".whl" in line]
    assert installs and "--no-deps" in installs[0]


def test_in_image_check_runs_outside_the_source_tree():
    final = " ".join(_stages()[-1])
    assert "cd / &&" in final
    assert "create_app(" in final and "startswith('/opt/venv/')" in final


def test_healthcheck_volume_token_and_bind():
    final = _stages()[-1]
    text = "\n".join(final)
    assert any(line.startswith("HEALTHCHECK") and "/api/health" in line for line in final)
    assert 'VOLUME ["/data"]' in text
    assert "TWEEZERS_HOST=0.0.0.0" in text and "TWEEZERS_DATABASE=/data/" in text
    assert "TWEEZERS_TOKEN" not in text  # the token is the user's, never baked in
    assert final[-1] == "USER tweezers"  # the server never runs as root


def test_dockerignore_keeps_stale_build_output_out():
    ignored = {line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()}
    for entry in ("build", "dist", "*.egg-info", ".venv", "**/__pycache__"):
        assert entry in ignored, entry


def test_wheel_built_as_in_the_image_holds_the_real_modules(tmp_path):
    """The first stage's build (pip wheel, with the build requirements of pyproject.toml) from
    a copy of what the image copies: the real modules and the page's files are in the wheel."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        (src / name).write_bytes((ROOT / name).read_bytes())
    for package in ("instrument", "server", "web"):
        subprocess.run(["cp", "-r", str(ROOT / package), str(src / package)], check=True)
    dist = tmp_path / "dist"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
         "--wheel-dir", str(dist), str(src)],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (wheel,) = dist.glob("mems_tweezers-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        assert b"__version__" in archive.read("instrument/__init__.py")
        for page in ("web/index.html", "web/app.js", "web/style.css",
                     "web/vendor/uPlot.iife.min.js"):
            assert page in names, page
        assert "server/main.py" in names and not any(n.startswith("tests/") for n in names)
