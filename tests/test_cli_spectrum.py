"""``tweezers spectrum``: the figure of K'(omega), K''(omega) and the fitted models, from a fresh
run, a saved result and a stored session; real images of the size asked; bad options refused."""

import contextlib
import io
import json

import matplotlib.image as mpimg
import pytest

from server.cli import main

ZENER = "zener:k_inf=0.008,k1=0.012,c1=6e-4"
QUICK = ["--frequencies", "3,10,30,100", "--periods", "4", "--seed", "2"]


def _run(argv):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        status = main(argv)
    return status, out.getvalue()


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """One fresh run drawn as a PNG, and the same measurement's result saved as JSON."""
    folder = tmp_path_factory.mktemp("spectrum")
    status, printed = _run(["spectrum", "--sample", ZENER, *QUICK, "--size", "5,4",
                            "--dpi", "80", "--out", str(folder / "fresh.png")])
    assert status == 0, printed
    status, printed = _run(["measure", "--sample", ZENER, *QUICK, "--json"])
    assert status == 0
    (folder / "result.json").write_text(printed)
    return folder


def _assert_png(path, width_px, height_px):
    img = mpimg.imread(path)  # decodes: a real PNG
    assert img.shape[:2] == (height_px, width_px)
    assert img.ndim == 3 and img[..., :3].std() > 0.05  # something is drawn


def test_a_fresh_run_writes_a_png_of_the_size_asked(saved):
    _assert_png(saved / "fresh.png", 400, 320)  # 5 x 4 in at 80 dpi


def test_a_saved_result_gives_vector_svg_and_pdf_with_the_models(saved):
    svg, pdf = saved / "spectrum.svg", saved / "spectrum.pdf"
    for path in (svg, pdf):
        status, printed = _run(["spectrum", "--result", str(saved / "result.json"),
                                "--out", str(path)])
        assert status == 0 and "selected: zener" in printed, printed
    text = svg.read_text()
    assert text.lstrip().startswith("<?xml") and "<svg" in text
    # Text stays text: every model's name is in the legend, the selected one marked.
    assert "zener (selected)" in text and "kelvin-voigt" in text and "K′ measured" in text
    assert pdf.read_bytes().startswith(b"%PDF")
    record = json.loads((saved / "result.json").read_text())
    assert len(record["result"]["spectrum"]) == 4 and record["result"]["models"]


def test_a_stored_session_is_drawn_from_the_server(server_url, tmp_path):
    from server.client import TweezersClient

    with TweezersClient(server_url) as client:
        session = client.create_session({
            "sample": {"model": "power-law", "k0": 0.01, "alpha": 0.2},
            "protocol": {"excitation": {"frequencies": [3, 10, 30, 100], "periods": 4}},
            "seed": 5})
        session = client.wait(session.id, timeout=120)
    assert session.status == "completed"
    out = tmp_path / "session.png"
    status, printed = _run(["spectrum", "--session", session.id, "--url", server_url,
                            "--size", "6,4.5", "--dpi", "50", "--out", str(out)])
    assert status == 0 and "selected: power-law" in printed, printed
    _assert_png(out, 300, 225)
    status, _ = _run(["spectrum", "--session", "no-such-session", "--url", server_url,
                      "--out", str(tmp_path / "x.png")])
    assert status == 2


@pytest.mark.parametrize("argv, message", [
    (["--out", "f.jpg", "--sample", ZENER], "the extension must be one of .png, .svg, .pdf"),
    (["--out", "f.png", "--size", "0,4", "--sample", ZENER], "expected a number > 0"),
    (["--out", "f.png", "--size", "5", "--sample", ZENER], "expected W,H in inches"),
    (["--out", "f.png", "--dpi", "5000", "--sample", ZENER], "--dpi must be in (0, 1200]"),
    (["--out", "f.png"], "give --k [N/m] and --c [N s/m], or --sample"),
])
def test_bad_options_are_refused_with_a_clear_message(argv, message, capsys, tmp_path,
                                                      monkeypatch):
    monkeypatch.chdir(tmp_path)
    try:  # argparse's own refusals exit; the command's return their status
        status = main(["spectrum", *argv])
    except SystemExit as exc:
        status = exc.code
    assert status == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "f.png").exists()


def test_an_unreachable_server_exits_3(tmp_path, capsys):
    from conftest import free_port

    status = main(["spectrum", "--session", "x", "--url", f"http://127.0.0.1:{free_port()}",
                   "--out", str(tmp_path / "x.png")])
    assert status == 3 and "cannot reach the server" in capsys.readouterr().err
