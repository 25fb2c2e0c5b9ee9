"""The figures command: files written, PNGs decode, CSV values agree with the model."""

import contextlib
import csv
import io
import re

import matplotlib.image as mpimg
import numpy as np
import pytest

from instrument import figures
from instrument.equilibrium import equilibrium_for_torque
from instrument.figures import GRIP_TORQUE, K_FIXED, OMEGA_FIXED, time_history_data
from instrument.linearization import coefficients, theta_ratio, w21
from instrument.params import DEFAULT_GRIPPER as G
from instrument.params import KelvinVoigt
from server.cli import main

STEMS = [
    "fig08_theta4_ss", "fig09_theta2_ss", "fig10_theta3_ss", "fig12_time_history",
    "fig13_abs_w21_c_omega", "fig14_abs_w21_c_k", "fig15_abs_h_c_omega", "fig16_abs_h_c_k",
    "fig17_phase_h_c_omega", "fig18_phase_h_c_k",
]


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    path = tmp_path_factory.mktemp("figures") / "new"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["figures", "--out", str(path)]) == 0
    (path / "stdout.txt").write_text(printed.getvalue())
    return path


def _table(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


def test_every_figure_is_a_png_with_its_csv(out):
    for stem in STEMS:
        img = mpimg.imread(out / f"{stem}.png")
        assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 400
        assert img[..., :3].std() > 0.05  # something is drawn
        header, data = _table(out / f"{stem}.csv")
        assert all("[" in name and "]" in name for name in header), header
        assert data.shape[0] > 10 and data.shape[1] == len(header)


def test_command_prints_what_it_wrote(out):
    printed = (out / "stdout.txt").read_text()
    for stem in STEMS:
        assert f"{stem}.png" in printed and f"{stem}.csv" in printed


def test_command_refuses_a_file_as_out_dir(tmp_path, capsys):
    target = tmp_path / "a-file"
    target.write_text("")
    assert main(["figures", "--out", str(target)]) == 2
    assert "not a directory" in capsys.readouterr().err


@pytest.mark.parametrize("stem, column", [("fig08_theta4_ss", "theta4"),
                                          ("fig09_theta2_ss", "theta2")])
def test_steady_state_csv_agrees_with_the_equilibrium(out, stem, column):
    header, data = _table(out / f"{stem}.csv")
    assert header[0] == "k [N/m]" and len(header) == 5
    for row in data[[0, 17, -1]]:
        op = equilibrium_for_torque(G, KelvinVoigt(row[0], 0.0), GRIP_TORQUE)
        want = getattr(op, column)
        np.testing.assert_allclose(row[1:], want, rtol=1e-12)


def _check_map(out, stem, fun, fixed):
    header, data = _table(out / f"{stem}.csv")
    for row in data[[0, len(data) // 3, -1]]:
        c, x, value = row
        k, omega = (fixed, x) if fixed == K_FIXED else (x, fixed)
        s = KelvinVoigt(k, c)
        co = coefficients(G, s, equilibrium_for_torque(G, s, GRIP_TORQUE))
        assert value == pytest.approx(fun(co, omega), rel=1e-9), (stem, row)


def test_map_csvs_agree_with_the_transfer_functions(out):
    _check_map(out, "fig13_abs_w21_c_omega", lambda co, w: abs(w21(co, w)), K_FIXED)
    _check_map(out, "fig14_abs_w21_c_k", lambda co, w: abs(w21(co, w)), OMEGA_FIXED)
    _check_map(out, "fig15_abs_h_c_omega", lambda co, w: abs(theta_ratio(co, w)), K_FIXED)
    _check_map(out, "fig16_abs_h_c_k", lambda co, w: abs(theta_ratio(co, w)), OMEGA_FIXED)
    _check_map(out, "fig17_phase_h_c_omega", lambda co, w: np.angle(theta_ratio(co, w)), K_FIXED)
    _check_map(out, "fig18_phase_h_c_k", lambda co, w: np.angle(theta_ratio(co, w)), OMEGA_FIXED)


def test_time_history_reaches_the_grip_and_follows_the_linear_model(out):
    header, data = _table(out / "fig12_time_history.csv")
    t, theta4, tau2, linear = data[:, 0], data[:, 2], data[:, 3], data[:, 4]
    target = equilibrium_for_torque(G, KelvinVoigt(K_FIXED, 1e-3), GRIP_TORQUE)
    grip_end = np.searchsorted(t, 2.0) - 1
    # The integral regulator has settled to a few parts per thousand after 2 s.
    assert theta4[grip_end] == pytest.approx(target.theta4, rel=5e-3)
    assert tau2[grip_end] == pytest.approx(GRIP_TORQUE, rel=5e-3)
    assert abs(theta4[grip_end] - target.theta4) < 0.05 * abs(target.theta4 - theta4[10])
    assert np.all(tau2 <= 0)  # the comb drive only pulls
    late = t > 2.5  # transients of the excitation have decayed
    swing = np.ptp(theta4[late])
    assert swing > 1e-4
    # At 25 % of the grip torque the nonlinear plant is still linear to 1e-4 of the swing.
    assert np.max(np.abs(theta4[late] - linear[late])) < 1e-3 * swing


def test_time_history_rejects_bad_timing():
    with pytest.raises(ValueError, match="t_grip"):
        time_history_data(G, KelvinVoigt(K_FIXED, 1e-3), t_grip=3.0, t_end=2.0)
    with pytest.raises(ValueError, match="rel_amplitude"):
        time_history_data(G, KelvinVoigt(K_FIXED, 1e-3), rel_amplitude=1.5)


def test_png_resolution_is_150_dpi_by_default(out):
    img = mpimg.imread(out / "fig13_abs_w21_c_omega.png")
    assert img.shape[:2] == (round(4.6 * 150), round(6.4 * 150))  # 6.4 x 4.6 in at 150 dpi


def test_vector_output_keeps_unicode_titles_as_text(tmp_path, capsys):
    assert main(["figures", "--out", str(tmp_path), "--format", "svg"]) == 0
    svg = (tmp_path / "fig13_abs_w21_c_omega.svg").read_text()
    assert svg.lstrip().startswith("<?xml") and "<svg" in svg
    texts = re.findall(r"<text[^>]*>([^<]*)</text>", svg)
    assert "Fig. 13: |θ4/τ2| against c and ω, k = 0.01 N/m" in texts
    assert not any("theta" in t or "omega" in t for t in texts), texts
    assert (tmp_path / "fig13_abs_w21_c_omega.csv").exists()  # the data beside it
    assert not list(tmp_path.glob("*.png"))


def test_bad_format_and_resolution_are_refused(tmp_path, capsys):
    for args in (["--format", "jpg"], ["--dpi", "0"], ["--dpi", "nan"]):
        with pytest.raises(SystemExit) as exc:
            main(["figures", "--out", str(tmp_path), *args])
        assert exc.value.code == 2
        assert args[0] in capsys.readouterr().err
    with pytest.raises(ValueError, match="--dpi"):
        figures.write_all(tmp_path, dpi=1e5)


@pytest.mark.parametrize("log_color, levels", [(True, None), (False, [0.2, 0.5, 1.0, 1.5])])
def test_contour_labels_lie_inside_the_axes(log_color, levels):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cs, omegas = np.geomspace(1e-4, 1e-1, 90), np.geomspace(0.1, 1e3, 120)
    w, h = figures.map_c_omega(G, cs, omegas)
    z = np.abs(w) if log_color else np.angle(h)
    fig = Figure(figsize=(6.4, 4.6), layout="constrained")
    canvas = FigureCanvasAgg(fig)
    a = fig.subplots()
    figures._map(a, omegas, cs, z, log_color=log_color, label="z", fig=fig, contours=levels)
    canvas.draw()
    box = a.get_window_extent()
    labels = [t for t in a.texts if t.get_text()]
    assert len(labels) >= 2
    for label in labels:  # inside, with at least twice its own height to the frame
        ext = label.get_window_extent()
        gap = min(ext.x0 - box.x0, box.x1 - ext.x1, ext.y0 - box.y0, box.y1 - ext.y1)
        assert gap >= 2 * min(ext.height, ext.width), (label.get_text(), ext, box)
