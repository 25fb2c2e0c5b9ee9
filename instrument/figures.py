"""The paper's simulation figures (Figs. 8-10, 12-18), regenerated from the model.

Each figure is computed by a pure function returning its data (``*_data``), then drawn by
:func:`write_all` as an image (PNG at a given resolution, or vector SVG or PDF) with the same
data beside it as a CSV whose header gives the units. Titles and labels use the paper's
symbols (θ, ω, τ); the contour labels of the maps sit inline, inside the axes.
Conventions of the figures:

- the grip is a constant torque ``tau2 = -2e-9 N m`` on jaw 2 (``tau4 = 0``), the operating
  point of MODEL.md's reference table; with a theta4 regulator the steady theta4 would be its
  set point whatever k, so Figs. 8-10 are drawn at fixed torque;
- ``k = 1e-2 N/m`` unless the figure varies k, maps in k use ``omega = 10 rad/s``;
- angles are the rotations from the initial configuration [rad] (``theta3`` too:
  ``delta theta3 = theta3 - theta3_hat``), magnitudes of theta4/tau2 in rad/(N m), phases of
  theta4 relative to theta2 in rad (positive: theta4 leads).

Drawing uses matplotlib's object API on the Agg canvas (no pyplot, no global state).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .dynamics import plant_vector, rhs
from .equilibrium import equilibrium_for_torque
from .kinematics import sample_state
from .linearization import coefficients, frequency_response_map, w21
from .params import DEFAULT_GRIPPER, GripperParams, KelvinVoigt

__all__ = [
    "GRIP_TORQUE",
    "K_FIXED",
    "OMEGA_FIXED",
    "INTEGRAL_GAIN",
    "Table",
    "steady_state_data",
    "time_history_data",
    "map_c_omega",
    "map_c_k",
    "grip_points",
    "write_all",
    "FORMATS",
    "DEFAULT_DPI",
]

GRIP_TORQUE = -2e-9  # [N m], grip on jaw 2 (MODEL.md's operating point)
K_FIXED = 1e-2  # [N/m], sample stiffness when a figure does not vary k
OMEGA_FIXED = 10.0  # [rad/s], excitation of the (c, k) maps (paper: c dominates above 5 rad/s)
INTEGRAL_GAIN = 2e-5  # [N m/(rad s)], integral-only grip regulator (stable for k in [1e-3, 1])
C_CURVES = (1e-4, 1e-3, 1e-2, 1e-1)  # [N s/m], the c values of Figs. 8-10
FORMATS = ("png", "svg", "pdf")  # image formats written (svg and pdf are vector)
DEFAULT_DPI = 150.0  # [dots per inch] of PNG images
MAX_DPI = 1200.0  # a 6.4 in figure at 1200 dpi is 7680 px wide: enough for any print


@dataclass(frozen=True)
class Table:
    """Columns of a figure's data: ``names[i]`` (with its unit) heads ``columns[i]``."""

    names: tuple[str, ...]
    columns: tuple[np.ndarray, ...]

    def write_csv(self, path: Path) -> None:
        """Write the table with a one-line header of names and units."""
        with open(path, "w", newline="") as fh:
            out = csv.writer(fh)
            out.writerow(self.names)
            out.writerows(zip(*(np.ravel(col) for col in self.columns), strict=True))


def grip_points(gripper: GripperParams, ks, tau2: float = GRIP_TORQUE):
    """Steady grip rotations ``(theta2, theta4)`` [rad] for each stiffness in ``ks`` (Eqs. 17-18).

    The steady state does not depend on c, so the sample is taken spring-only.
    """
    ops = [equilibrium_for_torque(gripper, KelvinVoigt(float(k), 0.0), tau2) for k in ks]
    return np.array([o.theta2 for o in ops]), np.array([o.theta4 for o in ops])


def steady_state_data(gripper: GripperParams, ks, cs=C_CURVES, tau2: float = GRIP_TORQUE) -> dict:
    """Steady theta2, theta4, delta theta3 [rad] against k for each c (Figs. 8-10).

    Returns a dict of arrays of shape ``(len(cs), len(ks))`` keyed ``theta2``, ``theta4``,
    ``theta3`` (rotation of BC from its rest inclination), plus ``k`` and ``c``.
    """
    ks = np.asarray(ks, dtype=float)
    th3_rest = float(sample_state(0.0, 0.0, gripper)[1])
    out = {"k": ks, "c": np.asarray(cs, dtype=float)}
    rows = {"theta2": [], "theta4": [], "theta3": []}
    for c in cs:
        ops = [equilibrium_for_torque(gripper, KelvinVoigt(float(k), float(c)), tau2) for k in ks]
        rows["theta2"].append([o.theta2 for o in ops])
        rows["theta4"].append([o.theta4 for o in ops])
        rows["theta3"].append([o.theta3 - th3_rest for o in ops])
    out.update({name: np.array(v) for name, v in rows.items()})
    return out


def time_history_data(
    gripper: GripperParams,
    sample: KelvinVoigt,
    *,
    t_grip: float = 2.0,
    t_end: float = 4.0,
    omega: float = 20.0,
    rel_amplitude: float = 0.25,
    tau2: float = GRIP_TORQUE,
    ki: float = INTEGRAL_GAIN,
    n_out: int = 2001,
) -> dict:
    """Grip under an integral regulator on theta4, then a sinusoidal torque (Fig. 12).

    For ``t < t_grip`` the regulator ``tau2 = Ki * integral(theta4_ref - theta4) dt`` (clamped
    to ``tau2 <= 0``: the comb drive only pulls) drives jaw 4 to the rotation ``theta4_ref``
    that the grip torque ``tau2`` gives at steady state. At ``t_grip`` the integrator is frozen
    at the torque it reached, ``tau2_0``, and ``eps sin(omega (t - t_grip))`` is added with
    ``eps = rel_amplitude |tau2_0|``. The nonlinear plant (Eqs. 14-15) is integrated by LSODA.

    Returns a dict with ``t`` [s], ``theta2``, ``theta4`` [rad], ``tau2`` [N m] and
    ``theta4_linear``: the linear sinusoidal steady state theta4_0 + |W21| eps sin(. + arg W21)
    (nan during the grip), and the scalars ``theta4_ref``, ``tau2_0``, ``eps``.
    """
    if not 0 < t_grip < t_end:
        raise ValueError(f"need 0 < t_grip < t_end, got t_grip={t_grip!r}, t_end={t_end!r}")
    if not 0 < rel_amplitude < 1:
        raise ValueError(f"rel_amplitude must be in (0, 1), got {rel_amplitude!r}")
    from scipy.integrate import solve_ivp  # here: the command line builds its parser cheaply

    target = equilibrium_for_torque(gripper, sample, tau2)
    p = plant_vector(gripper, sample)
    u = np.zeros(2)

    def grip(t, y):
        u[0] = min(ki * y[4], 0.0)
        error = target.theta4 - y[2]
        dz = 0.0 if (ki * y[4] >= 0.0 and error > 0.0) else error  # anti-windup at the clamp
        return np.append(rhs(t, y[:4], u, p), dz)

    t_out = np.linspace(0.0, t_end, n_out)
    first = t_out <= t_grip
    sol1 = solve_ivp(grip, (0.0, t_grip), np.zeros(5), method="LSODA", rtol=1e-8, atol=1e-14,
                     t_eval=t_out[first])
    tau2_0 = min(ki * sol1.y[4, -1], 0.0)
    eps = rel_amplitude * abs(tau2_0)

    def excite(t, x):
        u[0] = tau2_0 + eps * np.sin(omega * (t - t_grip))
        return rhs(t, x, u, p)

    sol2 = solve_ivp(excite, (t_grip, t_end), sol1.y[:4, -1], method="LSODA", rtol=1e-8,
                     atol=1e-14, t_eval=t_out[~first])
    if not (sol1.success and sol2.success):
        raise RuntimeError(f"time history integration failed: {sol1.message} / {sol2.message}")
    t = np.concatenate([sol1.t, sol2.t])
    x = np.concatenate([sol1.y[:4], sol2.y], axis=1)
    torque = np.concatenate([np.minimum(ki * sol1.y[4], 0.0),
                             tau2_0 + eps * np.sin(omega * (sol2.t - t_grip))])
    held = equilibrium_for_torque(gripper, sample, tau2_0)
    resp = w21(coefficients(gripper, sample, held), omega)  # Eqs. 41-42
    linear = np.full_like(t, np.nan)
    after = t > t_grip
    linear[after] = held.theta4 + abs(resp) * eps * np.sin(
        omega * (t[after] - t_grip) + np.angle(resp)
    )
    return {"t": t, "theta2": x[0], "theta4": x[2], "tau2": torque, "theta4_linear": linear,
            "theta4_ref": target.theta4, "tau2_0": tau2_0, "eps": eps, "omega": omega}


def map_c_omega(gripper: GripperParams, cs, omegas, k: float = K_FIXED, tau2: float = GRIP_TORQUE):
    """W21 and H on the (c, omega) grid at stiffness ``k`` (Figs. 13, 15, 17).

    Returns complex arrays of shape ``(len(cs), len(omegas))``.
    """
    th2, th4 = grip_points(gripper, [k], tau2)
    c = np.asarray(cs, float)[:, None]
    return frequency_response_map(gripper, k, c, np.asarray(omegas, float)[None, :], th2[0], th4[0])


def map_c_k(gripper: GripperParams, cs, ks, omega: float = OMEGA_FIXED, tau2: float = GRIP_TORQUE):
    """W21 and H on the (c, k) grid at frequency ``omega`` (Figs. 14, 16, 18).

    Returns complex arrays of shape ``(len(cs), len(ks))``; each k has its own grip point.
    """
    ks = np.asarray(ks, float)
    th2, th4 = grip_points(gripper, ks, tau2)
    c = np.asarray(cs, float)[:, None]
    return frequency_response_map(gripper, ks[None, :], c, omega, th2[None, :], th4[None, :])


# ---------------------------------------------------------------------------- drawing


def _figure(title: str, ncols: int = 1, nrows: int = 1, size=(6.4, 4.6)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    fig.suptitle(title)
    return fig, axes


@dataclass(frozen=True)
class _Output:
    """Where and how the figures are written."""

    folder: Path
    fmt: str = "png"
    dpi: float = DEFAULT_DPI  # [dots per inch], PNG only
    written: list[Path] = field(default_factory=list)  # paths written, in order


def _save(fig, table: Table, out: _Output, stem: str) -> None:
    import matplotlib  # here, as the rest of matplotlib: the command line starts without it

    image, data = out.folder / f"{stem}.{out.fmt}", out.folder / f"{stem}.csv"
    # svg/pdf: no creation date, so the same model writes the same file
    metadata = {"Date": None} if out.fmt in ("svg", "pdf") else None
    # svg keeps its text as text (searchable, editable), not as glyph outlines
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        fig.savefig(image, dpi=out.dpi, format=out.fmt, metadata=metadata)
    table.write_csv(data)
    out.written.extend([image, data])


def _steady_figures(g: GripperParams, out: _Output) -> None:
    ks = np.geomspace(1e-3, 1.0, 40)
    data = steady_state_data(g, ks)
    # (figure, symbol in the title, in the axis label, in the CSV header)
    labels = {"theta4": (8, "θ4,ss", r"$\theta_{4,ss}$", "theta4,ss"),
              "theta2": (9, "θ2,ss", r"$\theta_{2,ss}$", "theta2,ss"),
              "theta3": (10, "Δθ3,ss", r"$\Delta\theta_{3,ss}$", "delta theta3,ss")}
    styles = ["-", "--", ":", "-."]
    for name, (num, title, tex, plain) in labels.items():
        fig, ax = _figure(f"Fig. {num}: steady {title} against k (grip torque τ2 = −2 nN m)")
        a = ax[0, 0]
        for i, c in enumerate(data["c"]):
            a.semilogx(ks, data[name][i], styles[i % 4], lw=2.5 - 0.5 * i, label=f"c = {c:g} N s/m")
        a.set_xlabel("sample stiffness k [N/m]")
        a.set_ylabel(f"{tex} [rad]")
        a.grid(True, which="both", alpha=0.3)
        a.legend(title="curves coincide: no c dependence", fontsize=8)
        names = ["k [N/m]"] + [f"{plain} [rad] at c={c:g} N s/m" for c in data["c"]]
        _save(fig, Table(tuple(names), (ks, *data[name])), out, f"fig{num:02d}_{name}_ss")


def _time_figure(g: GripperParams, out: _Output) -> None:
    d = time_history_data(g, KelvinVoigt(K_FIXED, 1e-3))
    fig, ax = _figure(
        f"Fig. 12: grip (integral regulator) then torque sine, k = {K_FIXED:g} N/m, c = 1e-3 N s/m",
        nrows=2, size=(7.2, 5.6),
    )
    a, b = ax[0, 0], ax[1, 0]
    a.plot(d["t"], d["theta4"] * 1e3, label=r"$\theta_4$ (nonlinear plant)")
    a.plot(d["t"], d["theta4_linear"] * 1e3, "--", label=r"linear prediction $|W_{21}|\varepsilon$")
    a.axhline(d["theta4_ref"] * 1e3, color="0.5", lw=0.8, label=r"grip target $\theta_4^0$")
    a.set_ylabel(r"$\theta_4$ [mrad]")
    a.legend(fontsize=8, loc="upper right")
    a.grid(True, alpha=0.3)
    b.plot(d["t"], d["tau2"] * 1e9, color="C3")
    b.set_ylabel(r"$\tau_2$ [nN m]")
    b.set_xlabel("time t [s]")
    b.grid(True, alpha=0.3)
    b.set_title(f"ω = {d['omega']:g} rad/s, ε = {d['eps'] * 1e9:.2f} nN m", fontsize=9)
    table = Table(("t [s]", "theta2 [rad]", "theta4 [rad]", "tau2 [N m]",
                   "theta4 linear prediction [rad]"),
                  (d["t"], d["theta2"], d["theta4"], d["tau2"], d["theta4_linear"]))
    _save(fig, table, out, "fig12_time_history")


def _level_text(level: float) -> str:
    """A contour level of a log map as ``3e5``, ``1e6`` (``%g`` would write ``300000``)."""
    mantissa, _, exponent = f"{level:.0e}".partition("e")
    return f"{mantissa}e{int(exponent)}"


def _label_points(cs, x, y, margin: float = 0.12) -> list[tuple[float, float]]:
    """A point on each contour level's line for its label: the vertex nearest the middle of
    the log-log axes, among those at least ``margin`` (fraction of each span) from the frame."""
    lx, ly = np.log10([np.min(x), np.max(x)]), np.log10([np.min(y), np.max(y)])
    centre = np.array([lx.mean(), ly.mean()])
    span = np.array([lx[1] - lx[0], ly[1] - ly[0]])
    points = []
    for segments in cs.allsegs:
        v = np.concatenate([seg for seg in segments if len(seg)] or [np.empty((0, 2))])
        v = v[np.all(v > 0, axis=1)]
        if not len(v):
            continue
        u = (np.log10(v) - [lx[0], ly[0]]) / span  # position in the axes, 0..1
        inside = np.all((u > margin) & (u < 1 - margin), axis=1)
        if not inside.any():
            continue
        d = np.linalg.norm((np.log10(v[inside]) - centre) / span, axis=1)
        points.append(tuple(v[inside][np.argmin(d)]))
    return points


def _map(a, x, y, z, *, log_color: bool, label: str, fig, contours=None):
    from matplotlib.colors import LogNorm

    # the log scales and limits first: the inline labels cut their lines in screen space
    a.set_xscale("log")
    a.set_yscale("log")
    a.set_xlim(np.min(x), np.max(x))
    a.set_ylim(np.min(y), np.max(y))
    # the mesh is rasterized in vector output (thousands of cells); lines and text stay vector
    mesh = a.pcolormesh(x, y, z, shading="auto", cmap="viridis", rasterized=True,
                        norm=LogNorm() if log_color else None)
    if contours is None and log_color:
        lo, hi = np.log10(np.nanmin(z)), np.log10(np.nanmax(z))
        contours = [m * 10.0**e for e in range(int(np.floor(lo)), int(np.ceil(hi)) + 1)
                    for m in (1, 3) if lo < np.log10(m * 10.0**e) < hi]
    if contours is not None:
        cs = a.contour(x, y, z, levels=contours, colors="w", linewidths=0.6)
        # one inline label per level, at the point of its line nearest the middle of the
        # axes (in log coordinates): never on the frame, where it would be cut
        a.clabel(cs, inline=True, inline_spacing=3, fontsize=7, fmt=_level_text if log_color else "%g",
                 manual=_label_points(cs, x, y))
    fig.colorbar(mesh, ax=a, label=label)


def _map_figures(g: GripperParams, out: _Output) -> None:
    cs = np.geomspace(1e-4, 1e-1, 90)
    omegas = np.geomspace(0.1, 1e3, 120)  # below the 4898 rad/s jaw resonance
    ks = np.geomspace(1e-3, 1.0, 90)
    w_co, h_co = map_c_omega(g, cs, omegas)
    w_ck, h_ck = map_c_k(g, cs, ks)
    c_col_o, o_col = np.meshgrid(cs, omegas, indexing="ij")
    c_col_k, k_col = np.meshgrid(cs, ks, indexing="ij")
    specs = [
        (13, "abs_w21_c_omega", "|θ4/τ2| against c and ω", np.abs(w_co), True,
         r"$|\theta_4/\tau_2|$ [rad/(N m)]", "abs theta4/tau2 [rad/(N m)]", "omega"),
        (14, "abs_w21_c_k", "|θ4/τ2| against c and k", np.abs(w_ck), True,
         r"$|\theta_4/\tau_2|$ [rad/(N m)]", "abs theta4/tau2 [rad/(N m)]", "k"),
        (15, "abs_h_c_omega", "|θ4/θ2| against c and ω", np.abs(h_co), True,
         r"$|\theta_4/\theta_2|$ [-]", "abs theta4/theta2 [-]", "omega"),
        (16, "abs_h_c_k", "|θ4/θ2| against c and k", np.abs(h_ck), True,
         r"$|\theta_4/\theta_2|$ [-]", "abs theta4/theta2 [-]", "k"),
        (17, "phase_h_c_omega", "phase of θ4 relative to θ2 against c and ω",
         np.angle(h_co), False, r"$\Delta\varphi_{\theta_4,\theta_2}$ [rad]",
         "phase theta4 - theta2 [rad]", "omega"),
        (18, "phase_h_c_k", "phase of θ4 relative to θ2 against c and k",
         np.angle(h_ck), False, r"$\Delta\varphi_{\theta_4,\theta_2}$ [rad]",
         "phase theta4 - theta2 [rad]", "k"),
    ]
    for num, stem, what, z, log_color, label, column, axis in specs:
        if axis == "omega":
            title = f"Fig. {num}: {what}, k = {K_FIXED:g} N/m"
            x, xlabel = omegas, "excitation frequency ω [rad/s]"
            cols = (c_col_o, o_col)
            names = ("c [N s/m]", "omega [rad/s]", column)
        else:
            title = f"Fig. {num}: {what}, ω = {OMEGA_FIXED:g} rad/s"
            x, xlabel = ks, "sample stiffness k [N/m]"
            cols = (c_col_k, k_col)
            names = ("c [N s/m]", "k [N/m]", column)
        fig, ax = _figure(title)
        a = ax[0, 0]
        levels = None if log_color else [0.2, 0.5, 1.0, 1.5]
        _map(a, x, cs, z, log_color=log_color, label=label, fig=fig, contours=levels)
        a.set_xlabel(xlabel)
        a.set_ylabel("sample damping c [N s/m]")
        _save(fig, Table(names, (*cols, z)), out, f"fig{num:02d}_{stem}")


def write_all(out_dir, gripper: GripperParams = DEFAULT_GRIPPER, *, fmt: str = "png",
              dpi: float = DEFAULT_DPI) -> list[Path]:
    """Compute and write every figure (image + CSV) into ``out_dir``; return the paths written.

    Parameters
    ----------
    out_dir : path
        Folder to write into (created if missing).
    gripper : GripperParams
        The device (Table 1).
    fmt : {"png", "svg", "pdf"}
        Image format; svg and pdf are vector.
    dpi : float
        Resolution of PNG images [dots per inch], in (0, 1200].

    Raises ``ValueError`` if ``out_dir`` exists and is not a directory, or for an unknown
    format or a resolution out of range.
    """
    if fmt not in FORMATS:
        raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if not 0 < dpi <= MAX_DPI:
        raise ValueError(f"--dpi must be in (0, {MAX_DPI:g}], got {dpi!r}")
    folder = Path(out_dir)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"--out {str(folder)!r} exists and is not a directory")
    folder.mkdir(parents=True, exist_ok=True)
    out = _Output(folder, fmt, float(dpi))
    _steady_figures(gripper, out)
    _map_figures(gripper, out)
    _time_figure(gripper, out)
    return list(out.written)
