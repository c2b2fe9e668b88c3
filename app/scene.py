"""The 3D scene of one browser tab: the wall, the measured and the simulated chain.

Rods are one batched cylinder mesh per chain and hinges one batched sphere mesh, so a
frame of playback is four small messages whatever N is. The model plane (x along the
wall, y along the wall normal) is drawn as the world x–z plane, z up, and lengths are
divided by N so the cilium always has length 1 on screen.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import trimesh
import viser

from cilia_core.chain import joint_positions

CAMERA_POSITION = (0.3, -1.55, 0.75)
CAMERA_LOOK_AT = (0.05, 0.0, 0.42)
"""The start view of every tab and of the exported animation."""

MEASURED_RGB = (52, 120, 246)
SIMULATED_RGB = (255, 140, 40)
WALL_RGB = (180, 170, 160)

ColourBy = Literal["chain colour", "K_i (whole beat)", "force residual (now)"]

_CYLINDER = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=14)
_SPHERE = trimesh.creation.icosphere(subdivisions=2, radius=1.0)


def colormap(values: np.ndarray, *, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """Map values to RGB uint8 with a perceptually ordered blue→yellow→red ramp."""
    v = np.asarray(values, dtype=float)
    finite = np.isfinite(v)
    if lo is None:
        lo = float(v[finite].min()) if finite.any() else 0.0
    if hi is None:
        hi = float(v[finite].max()) if finite.any() else 1.0
    span = hi - lo if hi > lo else 1.0
    u = np.clip(np.where(finite, (v - lo) / span, 0.0), 0.0, 1.0)
    stops = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    rgb = np.array(_RAMP, float)
    out = np.stack([np.interp(u, stops, rgb[:, k]) for k in range(3)], axis=-1)
    return out.astype(np.uint8)


def colour_key_html(lo: float, hi: float, label: str) -> str:
    """The colour scale of :func:`colormap` as an HTML bar with its end values."""
    stops = ", ".join(f"rgb{tuple(c)}" for c in _RAMP)
    return (
        f'<div style="font-size:0.8em;margin:2px 0 6px">{label}'
        f'<div style="height:12px;border-radius:3px;background:linear-gradient(to right, {stops})"></div>'
        f'<div style="display:flex;justify-content:space-between"><span>{lo:.3g}</span><span>{hi:.3g}</span></div>'
        "</div>"
    )


_RAMP = ((48, 18, 59), (40, 140, 220), (60, 210, 120), (250, 200, 40), (200, 30, 20))


def diverging(values: np.ndarray) -> np.ndarray:
    """Map signed values to RGB uint8: blue (negative), white (zero), red (positive)."""
    v = np.asarray(values, dtype=float)
    finite = np.isfinite(v)
    scale = float(np.abs(v[finite]).max()) if finite.any() else 1.0
    u = np.clip(np.where(finite, v / (scale or 1.0), 0.0), -1.0, 1.0)
    stops = np.array([-1.0, 0.0, 1.0])
    rgb = np.array([[40, 80, 200], [245, 245, 245], [200, 40, 40]], float)
    out = np.stack([np.interp(u, stops, rgb[:, k]) for k in range(3)], axis=-1)
    return out.astype(np.uint8)


class _Chain:
    """One chain drawn as rods plus hinge spheres."""

    def __init__(
        self,
        scene: viser.SceneApi,
        name: str,
        rgb: tuple[int, int, int],
        *,
        radius: float,
        depth: float,
        opacity: float | None,
    ) -> None:
        self._scene = scene
        self._name = name
        self._rgb = rgb
        self._radius = radius
        self._depth = depth
        self._opacity = opacity
        self._n = 0
        self._rods: viser.BatchedMeshHandle | None = None
        self._hinges: viser.BatchedMeshHandle | None = None
        self.visible = True

    def draw(self, phi: np.ndarray, colours: np.ndarray | None = None) -> None:
        """Place the chain for absolute angles ``phi`` (N,)."""
        n = int(phi.shape[0])
        joints = joint_positions(phi) / n  # (N+1, 2) in units of the cilium length
        world = np.zeros((n + 1, 3))
        world[:, 0] = joints[:, 0]
        world[:, 1] = self._depth
        world[:, 2] = joints[:, 1]
        centres = 0.5 * (world[:-1] + world[1:])
        # Cylinder axis is +z; a turn by φ about +y points it along (sin φ, 0, cos φ).
        wxyz = np.zeros((n, 4))
        wxyz[:, 0] = np.cos(phi / 2)
        wxyz[:, 2] = np.sin(phi / 2)
        # Thin rods for long chains, so hinges never swallow the rods between them.
        r = self._radius * min(1.0, 12.0 / n)
        scales = np.tile([r, r, 1.0 / n], (n, 1))
        rod_rgb = np.tile(self._rgb, (n, 1)) if colours is None else colours
        if n != self._n or self._rods is None or self._hinges is None:
            self._remove()
            self._rods = self._scene.add_batched_meshes_simple(
                f"{self._name}/rods",
                _CYLINDER.vertices,
                _CYLINDER.faces,
                batched_wxyzs=wxyz,
                batched_positions=centres,
                batched_scales=scales,
                batched_colors=rod_rgb,
                opacity=self._opacity,
                lod="off",
                visible=self.visible,
            )
            self._hinges = self._scene.add_batched_meshes_simple(
                f"{self._name}/hinges",
                _SPHERE.vertices,
                _SPHERE.faces,
                batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (n + 1, 1)),
                batched_positions=world,
                batched_scales=np.full(n + 1, 1.25 * r),
                batched_colors=self._rgb,
                opacity=self._opacity,
                lod="off",
                visible=self.visible,
            )
            self._n = n
            return
        self._rods.batched_positions = centres
        self._rods.batched_wxyzs = wxyz
        self._rods.batched_colors = rod_rgb
        self._hinges.batched_positions = world

    def set_opacity(self, opacity: float | None) -> None:
        """Change the opacity (the meshes are rebuilt at the next draw)."""
        if opacity != self._opacity:
            self._opacity = opacity
            self.forget()

    def set_visible(self, visible: bool) -> None:
        self.visible = visible
        for handle in (self._rods, self._hinges):
            if handle is not None:
                handle.visible = visible

    def forget(self) -> None:
        """Recreate the meshes at the next draw."""
        self._n = 0

    def _remove(self) -> None:
        for handle in (self._rods, self._hinges):
            if handle is not None:
                handle.remove()
        self._rods = self._hinges = None


class ChainScene:
    """Wall plus measured (blue) and simulated (orange) chains for one client."""

    def __init__(self, scene: viser.SceneApi) -> None:
        self._scene = scene
        self._add_wall()
        self.measured = _Chain(scene, "/measured", MEASURED_RGB, radius=0.02, depth=0.015, opacity=None)
        self.simulated = _Chain(scene, "/simulated", SIMULATED_RGB, radius=0.014, depth=-0.03, opacity=None)

    def _add_wall(self) -> None:
        # Lights are sent explicitly so that a recorded (exported) scene is lit like the app.
        self._scene.configure_environment_map("warehouse", environment_intensity=0.8)
        self._scene.configure_default_lights(True, cast_shadow=True)
        self._scene.set_up_direction("+z")
        self._scene.add_box(
            "/wall",
            color=WALL_RGB,
            dimensions=(1.8, 0.5, 0.04),
            position=(0.0, 0.0, -0.02),
        )

    def rebuild(self) -> None:
        """Re-send every node (for a recorder attached after the scene was built)."""
        self._add_wall()
        self.measured.forget()
        self.simulated.forget()

    def draw(
        self,
        phi_measured: np.ndarray,
        phi_simulated: np.ndarray | None,
        *,
        sim_colours: np.ndarray | None = None,
    ) -> None:
        """Draw one phase of the beat; a NaN simulation (verify off) is hidden.

        While the simulated chain carries a colour scale, the measured chain turns
        faint so that it never hides the colours.
        """
        self.measured.set_opacity(None if sim_colours is None else 0.25)
        self.measured.draw(phi_measured)
        if phi_simulated is not None and np.all(np.isfinite(phi_simulated)):
            self.simulated.draw(phi_simulated, sim_colours)
