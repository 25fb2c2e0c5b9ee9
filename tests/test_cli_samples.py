"""The command line's --sample: any sample model for measure (and run), clear errors otherwise."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _measure(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", "measure", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_measure_takes_a_sample_spec_and_prints_the_spectrum_and_models():
    proc = _measure("--sample", "kelvin-voigt:k=0.02,c=0.002", "--frequencies", "5,20,80",
                    "--periods", "6", "--seed", "5", "--json")
    assert proc.returncode == 0, proc.stderr
    record = json.loads(proc.stdout)
    assert record["truth"] == {"model": "kelvin-voigt", "k": 0.02, "c": 0.002}
    assert [p["omega"] for p in record["result"]["spectrum"]] == [5.0, 20.0, 80.0]
    assert record["result"]["selected_model"] == "kelvin-voigt"
    text = _measure("--sample", "kelvin-voigt:k=0.02,c=0.002", "--frequencies", "5,20,80",
                    "--periods", "6", "--seed", "5")
    assert text.returncode == 0, text.stderr
    assert "Spectrum K*(ω)" in text.stdout and "selected" in text.stdout


def test_a_bad_sample_spec_is_one_clear_line():
    for spec, words in (("jelly:k=1", "unknown sample model"),
                        ("zener:k_inf=0.01,k1=0.02", "zener.c1 is missing"),
                        ("power-law:k0=0.01,alpha=1.5", "alpha")):
        proc = _measure("--sample", spec, timeout=120)
        assert proc.returncode == 2
        assert words in proc.stderr and "Traceback" not in proc.stderr
    proc = _measure("--k", "0.01", timeout=120)  # half a Kelvin-Voigt sample
    assert proc.returncode == 2 and "--c" in proc.stderr and "Traceback" not in proc.stderr
