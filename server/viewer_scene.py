"""The 3D view's scene: the tweezers' frame, jaws, comb drives and sample as viser nodes.

:class:`Scene` builds the nodes once in a viser scene and :meth:`Scene.draw` moves them to a
:class:`ViewState` (the jaw rotations, torque and voltage of one sample), with the rotations
drawn magnified (see :mod:`server.viewer_geometry` for the convention and the geometry).
The GUI panel, the events and the replay are :mod:`server.viewer`'s.
"""

from __future__ import annotations

from dataclasses import dataclass

from instrument.params import GripperParams

from .viewer_geometry import (
    JAW_WIDTH,
    SAMPLE_WIDTH,
    SCENE_SCALE,
    Pose,
    comb_arcs,
    lift,
    pose,
    quat_z,
    strain_color,
)

__all__ = ["ViewState", "Scene", "JAW2_RGB", "JAW4_RGB", "FRAME_RGB", "STATOR_RGB"]

JAW2_RGB = (37, 99, 235)  # the page's colour for theta2
JAW4_RGB = (234, 88, 12)  # the page's colour for theta4
FRAME_RGB = (71, 85, 105)
STATOR_RGB = (148, 163, 184)


@dataclass(frozen=True)
class ViewState:
    """The sample the view shows."""

    theta2: float = 0.0  # [rad]
    theta4: float = 0.0  # [rad]
    tau2: float = 0.0  # [N m]
    v2: float = 0.0  # [V], drive voltage of comb 2
    t: float = 0.0  # [s], device time
    source: str = ""


class Scene:
    """The mechanism's nodes in ``server``'s scene (shared by every client).

    Parameters
    ----------
    server : viser.ViserServer
        Where to draw.
    gripper : GripperParams
        Geometry to draw (Table 1).

    Attributes
    ----------
    nodes : dict
        The viser scene handles by name (``"jaw2"``, ``"jaw4"``, ``"sample"``, ...).
    """

    def __init__(self, server, gripper: GripperParams):
        self.server = server
        self.gripper = gripper
        self.nodes: dict[str, object] = {}
        self._build()

    def _build(self) -> None:
        g, sc = self.gripper, self.server.scene
        h = g.comb.thickness
        sc.set_up_direction("+y")
        cam = self.server.initial_camera
        cam.position = (0.62, 0.3, 2.3)  # the mechanism left of the GUI panel
        cam.look_at = (0.62, 0.3, 0.0)
        cam.up = (0.0, 1.0, 0.0)
        n = self.nodes
        d = g.frame_length * SCENE_SCALE
        n["frame"] = sc.add_box(
            "/frame", color=FRAME_RGB, dimensions=(d, 0.08, h * SCENE_SCALE),
            position=(d / 2, -0.05, -h * SCENE_SCALE),
        )
        for name, x in (("A", 0.0), ("D", g.frame_length)):
            n[f"pivot_{name}"] = sc.add_icosphere(
                f"/pivot_{name}", radius=0.045, color=(30, 41, 59), position=lift([x, 0.0]),
            )
            n[f"label_{name}"] = sc.add_label(
                f"/label_{name}", name, position=lift([x, -0.07e-3]), anchor="top-center",
            )
        for j, rgb in ((2, JAW2_RGB), (4, JAW4_RGB)):
            n[f"jaw{j}"] = sc.add_box(
                f"/jaw{j}", color=rgb,
                dimensions=(g.jaw_length * SCENE_SCALE, JAW_WIDTH * SCENE_SCALE, h * SCENE_SCALE),
            )
            rotor, stator = comb_arcs(g, j)
            pivot = [0.0, 0.0] if j == 2 else [g.frame_length, 0.0]
            n[f"comb{j}_stator"] = sc.add_line_segments(
                f"/comb{j}_stator", lift(stator), STATOR_RGB, thickness=1.2,
                thickness_units="screen", position=lift(pivot),
            )
            # The rotor turns about its pivot with its jaw: a frame carries its fingers.
            n[f"comb{j}_rotor"] = sc.add_frame(
                f"/comb{j}_rotor", show_axes=False, position=lift(pivot),
            )
            sc.add_line_segments(
                f"/comb{j}_rotor/fingers", lift(rotor), rgb, thickness=1.2,
                thickness_units="screen",
            )
        n["sample"] = sc.add_box(
            "/sample", color=strain_color(0.0),
            dimensions=(g.rest_length * SCENE_SCALE, SAMPLE_WIDTH * SCENE_SCALE,
                        h * SCENE_SCALE),
        )
        for key, anchor in (("theta2", "center-right"), ("theta4", "center-left"),
                            ("u", "bottom-center"), ("tau2", "top-center"),
                            ("B", "center-right"), ("C", "center-left")):
            n[f"label_{key}"] = sc.add_label(f"/label_{key}", "", anchor=anchor)

    def draw(self, state: ViewState, magnification: float) -> Pose:
        """Move the nodes to ``state`` with rotations drawn ``magnification`` times larger."""
        g, n = self.gripper, self.nodes
        p = pose(state.theta2, state.theta4, g, magnification)
        mid_b = (p.a + p.b) / 2
        mid_c = (p.d + p.c) / 2
        mid_s = (p.b + p.c) / 2
        with self.server.atomic():
            n["jaw2"].position = lift(mid_b)
            n["jaw2"].wxyz = quat_z(p.th2t)
            n["jaw4"].position = lift(mid_c)
            n["jaw4"].wxyz = quat_z(p.th4t)
            n["comb2_rotor"].wxyz = quat_z(p.th2t - g.theta2_hat)
            n["comb4_rotor"].wxyz = quat_z(p.th4t - g.theta4_hat)
            sample = n["sample"]
            sample.position = lift(mid_s)
            sample.wxyz = quat_z(p.theta3)
            sample.dimensions = (max(p.length, 1e-9) * SCENE_SCALE, SAMPLE_WIDTH * SCENE_SCALE,
                                 g.comb.thickness * SCENE_SCALE)
            sample.color = strain_color(p.strain)
            n["label_theta2"].position = lift(mid_b + [-0.07e-3, 0.0])
            n["label_theta2"].text = f"θ2 = {state.theta2 * 1e3:+.3f} mrad"
            n["label_theta4"].position = lift(mid_c + [0.07e-3, 0.0])
            n["label_theta4"].text = f"θ4 = {state.theta4 * 1e3:+.3f} mrad"
            n["label_u"].position = lift(mid_s + [0.0, 0.11e-3])
            n["label_u"].text = f"u = {p.u * 1e6:+.3f} µm ({p.strain * 100:+.2f} %)"
            n["label_tau2"].position = lift([-0.55e-3, -1.0e-3])
            n["label_tau2"].text = f"τ2 = {state.tau2 * 1e9:+.3f} nN·m  (v2 = {state.v2:.2f} V)"
            n["label_B"].position = lift(p.b + [-0.045e-3, -0.01e-3])
            n["label_B"].text = "B"
            n["label_C"].position = lift(p.c + [0.045e-3, -0.01e-3])
            n["label_C"].text = "C"
        return p
