"""The ``tweezers`` command tree as a user runs it: measure, advise, serve, one entry point."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import httpx
import pytest
from conftest import ROOT, free_port

from instrument import __version__
from instrument.results import MeasurementResult, from_dict
from server.cli import COMMANDS, build_parser, main

QUICK = ["--k", "0.01", "--c", "0.001", "--frequencies", "5", "--periods", "5"]


def _env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("TWEEZERS_")}


def test_one_tree_lists_every_command_with_units_in_its_help():
    parser = build_parser()
    names = [m.rsplit(".", 1)[1] for m in COMMANDS]
    assert names == ["serve", "run", "calibrate", "campaign", "spectrum", "measure", "advise",
                     "figures", "emulate"]
    sub = next(a for a in parser._actions if a.dest == "command")
    helps = {name: sub.choices[name].format_help() for name in names}
    for name in ("run", "measure", "emulate"):  # the same sample options, the same words
        assert "stiffness of the virtual sample [N/m]" in helps[name]
        assert "damping of the virtual sample [N s/m]" in helps[name]
    for name in ("run", "measure", "spectrum"):
        for option in ("--frequencies", "--mode", "--amplitude", "--periods", "--pace",
                       "--noise", "--seed"):
            assert option in helps[name], (name, option)
    for text in helps.values():
        assert "N*s/m" not in text and "N·s/m" not in text  # help writes units as the API
    assert "--viewer-port" in helps["serve"]


def test_measure_json_carries_seed_config_version_and_truth(capsys):
    assert main(["measure", *QUICK, "--noise", "1e-6", "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert set(record) >= {"result", "seed", "config", "software_version", "truth"}
    assert isinstance(record["seed"], int)  # drawn, and said
    assert record["software_version"] == __version__
    assert record["truth"] == {"model": "kelvin-voigt", "k": 0.01, "c": 0.001}
    assert record["config"]["protocol"]["excitation"]["frequencies"] == [5.0]
    assert record["config"]["protocol"]["excitation"]["periods"] == 5
    assert record["config"]["noise"]["angle_std"] == 1e-6
    result = from_dict(MeasurementResult, record["result"])
    assert result.stiffness.quantity == "stiffness"
    assert result.stiffness.value == pytest.approx(0.01, rel=0.01)
    # the seed reported replays the run
    assert main(["measure", *QUICK, "--seed", str(record["seed"]), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["result"] == record["result"]


def test_measure_refuses_a_negative_stiffness_naming_the_option(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["measure", "--k", "-1", "--c", "0.001"])
    assert exc.value.code == 2
    assert "--k" in capsys.readouterr().err


def test_measure_to_a_target_reports_how_it_ended(capsys):
    args = ["measure", "--k", "0.017", "--c", "0.0029", "--noise", "1e-5", "--seed", "1",
            "--target", "c:1e-3", "--time-limit", "30"]
    assert main([*args, "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    protocol = record["config"]["protocol"]
    assert protocol["target"] == {"quantity": "damping", "relative_std": 1e-3, "time_limit": 30.0}
    assert protocol["excitation"]["waveform"] == "multisine"  # what a target plays
    result = from_dict(MeasurementResult, record["result"])
    assert result.target.met and result.target.reached <= 1e-3
    assert main(args) == 0  # the text says so too
    assert "target std(c)/c <= 0.001: met" in capsys.readouterr().out


@pytest.mark.parametrize("extra, option", [
    (["--target", "c:1e-3", "--waveform", "sine"], "--waveform"),
    (["--time-limit", "30"], "--time-limit"),
    (["--target", "k:1e-3", "--time-limit", "2"], "--time-limit"),
])
def test_measure_refuses_a_bad_target_naming_the_option(capsys, extra, option):
    assert main(["measure", "--k", "0.01", "--c", "0.001", *extra]) == 2
    assert f"tweezers measure: {option}" in capsys.readouterr().err


def test_measure_refuses_a_target_that_is_not_k_or_c_below_1(capsys):
    for spec in ("x:1e-3", "c:2", "c"):
        with pytest.raises(SystemExit) as exc:
            main(["measure", "--k", "0.01", "--c", "0.001", "--target", spec])
        assert exc.value.code == 2
        assert "--target" in capsys.readouterr().err


def test_advise_warns_of_an_unstable_gain_and_exits_1(capsys):
    assert main(["advise", "--ki", "1"]) == 1
    err = capsys.readouterr().err
    assert "UNSTABLE" in err and "--force" in err
    assert main(["advise", "--ki", "1", "--force"]) == 0
    assert "UNSTABLE" in capsys.readouterr().err
    assert main(["advise"]) == 0  # the proposed gain: no warning
    assert capsys.readouterr().err == ""


def test_advise_warns_of_a_margin_below_the_target(capsys):
    main(["advise"])
    out = capsys.readouterr().out
    proposed = float(out.split("Ki = ")[1].split()[0])
    assert main(["advise", "--ki", str(proposed * 2)]) == 0  # margin 1.5: stable, below 3
    err = capsys.readouterr().err
    assert "below the target" in err and "UNSTABLE" not in err


# -- serve, as a user starts it ------------------------------------------------------------


def _serve(*args: str, tmp_path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--db", str(tmp_path / "s.sqlite3"),
         "--log-level", "warning", *args],
        cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def test_serve_on_a_busy_port_is_one_error_line_and_no_url(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = _serve("--port", str(port), "--no-viewer", tmp_path=tmp_path)
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert "http://" not in out
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert f"127.0.0.1:{port} is in use" in lines[0] and "--port" in lines[0]


def test_serve_on_a_busy_viewer_port_says_so(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = _serve("--port", str(free_port()), "--viewer-port", str(port), tmp_path=tmp_path)
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and "http://" not in out
    assert "--viewer-port" in err and f":{port} is in use" in err


def test_serve_prints_the_urls_once_bound_then_ready(tmp_path):
    port, viewer_port = free_port(), free_port()
    proc = _serve("--port", str(port), "--viewer-port", str(viewer_port), tmp_path=tmp_path)
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 180
        while not any(line.startswith("ready") for line in lines):
            assert time.monotonic() < deadline and proc.poll() is None, lines
            line = proc.stdout.readline()
            lines.append(line.strip())
            if line.startswith("MEMS tweezers: open"):
                # the port is bound when the URL is printed: it answers at once
                assert httpx.get(f"http://127.0.0.1:{port}/", timeout=10).status_code == 200
        assert f"http://127.0.0.1:{port}/" in lines[0]
        assert f"3D view: http://127.0.0.1:{viewer_port}" in lines
        assert httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=10).status_code == 200
        info = httpx.get(f"http://127.0.0.1:{port}/api/viewer", timeout=10).json()
        assert info["url"].endswith(f":{viewer_port}")
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_the_page_is_the_packages_own_whatever_the_working_directory_holds(tmp_path):
    decoy = tmp_path / "web"
    decoy.mkdir()
    (decoy / "__init__.py").write_text("")
    (decoy / "index.html").write_text("<html><title>DECOY</title></html>")
    port = free_port()
    env = {**_env(), "TWEEZERS_DATABASE": str(tmp_path / "d.sqlite3"), "TWEEZERS_VIEWER": "0",
           "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "server.main:app", "--port", str(port),
         "--log-level", "warning"],
        cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                page = httpx.get(f"http://127.0.0.1:{port}/", timeout=10)
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline and proc.poll() is None
                time.sleep(0.2)
        assert page.status_code == 200
        assert "DECOY" not in page.text
        assert "MEMS tweezers · viscoelastic measurement" in page.text
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_the_compile_message_is_for_a_first_start_only(tmp_path, monkeypatch):
    from server.cli.serve import simulator_cached

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    assert not simulator_cached()
    index = tmp_path / "instrument_0123" / "simulator._run-133.py311.nbi"
    index.parent.mkdir()
    index.write_bytes(b"")
    assert simulator_cached()


def test_the_command_tree_is_built_without_the_web_layers_libraries():
    """A fresh `tweezers measure` pays for no import of the commands it does not run: the
    parser of every command is built without httpx, pydantic or asyncio."""
    code = ("import sys; from server.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('httpx', 'pydantic', 'asyncio') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=_env(), cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]"


def test_the_entry_point_runs_the_command_with_the_collector_on_and_exits_with_its_status(
        tmp_path):
    """`tweezers` (``entry``): the parser's imports are frozen out of the collector's way, the
    command runs with the collector enabled (its cyclic garbage is finalized at exit), and the
    process exits with the command's status."""
    (tmp_path / "probe_command.py").write_text(
        "import gc\n"
        "class Cycle:\n"
        "    def __init__(self, path):\n"
        "        self.me, self.out = self, open(path, 'w')\n"
        "        self.out.write('data ')\n"
        "    def __del__(self):\n"
        "        self.out.write('finalized')\n"
        "        self.out.close()\n"
        "def register(sub):\n"
        "    p = sub.add_parser('probe')\n"
        "    p.set_defaults(func=run)\n"
        "def run(args):\n"
        "    print(gc.isenabled(), gc.get_freeze_count() > 0)\n"
        "    Cycle('cycle.txt')  # garbage in a reference cycle, finalized at exit as usual\n"
        "    return 3\n")
    env = {**_env(), "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}
    out = subprocess.run([sys.executable, "-c", "from instrument.cli import entry; "
                          "entry(('probe_command',))", "probe"],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert out.returncode == 3, out.stderr
    assert out.stdout.split() == ["True", "True"]
    assert (tmp_path / "cycle.txt").read_text() == "data finalized"
    refused = subprocess.run([sys.executable, "-m", "server.cli", "measure", "--k", "-1"],
                             capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=120)
    assert refused.returncode == 2 and "--k" in refused.stderr
