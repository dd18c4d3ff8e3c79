"""The 3D view: the H-gate of the profile and the lever, moved by a simulation replay or rig telemetry.

Gate coordinates (shift x forward, select y to the right, m at the knob, `physics.gate`) map to the
world as x forward, -y (viser is z-up and right-handed, so the driver's right is -y), z up. The knob
sits on the gate plane z = 0; the lever pivots `LEVER_LENGTH_M` below it.
"""

from __future__ import annotations

import numpy as np
import viser

from physics import LAYOUT_NAMES
from physics.gate import gate_geometry
from profiles import Profile

LEVER_LENGTH_M = 0.18
KNOB_RADIUS_M = 0.012
GATE_COLOR = (73, 80, 87)
TRAIL_COLOR = (28, 126, 214)


def world(x: float, y: float, z: float = 0.0) -> tuple[float, float, float]:
    """Gate (x, y) in m to world coordinates."""
    return (float(x), -float(y), float(z))


class GateScene:
    """The H-gate, the lever and the path of the last replay, in one client's scene."""

    def __init__(self, scene: viser.SceneApi):
        self._scene = scene
        self._gate_nodes: list[viser.SceneNodeHandle] = []
        scene.add_grid(
            "/floor", width=0.3, height=0.3, cell_size=0.01, section_size=0.05, position=(0.0, 0.0, -LEVER_LENGTH_M)
        )
        self._lever = scene.add_line_segments(
            "/lever/rod", np.array([[world(0, 0, -LEVER_LENGTH_M), world(0, 0)]]), (40, 40, 40), thickness=0.006
        )
        self._knob = scene.add_icosphere(
            "/lever/knob", radius=KNOB_RADIUS_M, color=(20, 20, 20), position=world(0, 0, KNOB_RADIUS_M * 0.6)
        )
        self._trail: viser.SceneNodeHandle | None = None
        self._knob_xy = (0.0, 0.0)
        self._layout: tuple | None = None

    def show_gate(self, profile: Profile) -> None:
        """Draw the gate of `profile`: the neutral lane, the slots of its planes, the gear names."""
        geometry = gate_geometry(profile.gate)
        layout_name = LAYOUT_NAMES[int(profile.gate["gate.layout"])]
        key = (layout_name, tuple(sorted(geometry.items())))
        if key == self._layout:
            return
        self._layout = key
        for node in self._gate_nodes:
            node.remove()
        self._gate_nodes = []
        planes_y = sorted({y for g, (_, y) in geometry.items() if g != "N"})
        segments = [[world(0.0, planes_y[0]), world(0.0, planes_y[-1])]]
        for gear, (x, y) in geometry.items():
            if gear == "N":
                continue
            segments.append([world(0.0, y), world(x, y)])
            self._gate_nodes.append(
                self._scene.add_label(
                    f"/gate/label_{gear}",
                    gear,
                    position=world(x * 1.18, y, 0.004),
                    font_screen_scale=1.4,
                    anchor="center-center",
                )
            )
        self._gate_nodes.append(
            self._scene.add_line_segments("/gate/slots", np.array(segments), GATE_COLOR, thickness=0.004)
        )
        self._gate_nodes.append(
            self._scene.add_label(
                "/gate/title",
                f"gate {layout_name}",
                position=world(-0.09, planes_y[-1] + 0.01, 0.0),
                font_screen_scale=0.9,
            )
        )

    @property
    def knob(self) -> tuple[float, float]:
        """Where the knob is drawn: gate position (x, y), m."""
        return self._knob_xy

    def move_knob(self, x: float, y: float) -> None:
        """Put the knob at gate position (x, y), m."""
        self._knob_xy = (float(x), float(y))
        top = world(x, y)
        self._lever.points = np.array([[world(0, 0, -LEVER_LENGTH_M), top]])
        self._knob.position = (top[0], top[1], KNOB_RADIUS_M * 0.6)

    def show_path(self, path_xy: np.ndarray | None) -> None:
        """Draw (or clear, with None) the knob path of a replay, (m, 2) gate positions."""
        if self._trail is not None:
            self._trail.remove()
            self._trail = None
        if path_xy is None or len(path_xy) < 2:
            return
        pts = np.column_stack([path_xy[:, 0], -path_xy[:, 1], np.full(len(path_xy), 0.002)])
        self._trail = self._scene.add_line_segments(
            "/replay/path", np.stack([pts[:-1], pts[1:]], axis=1), TRAIL_COLOR, thickness=0.002
        )
