"""The Teach tab: presets that walk a class through the paper's story, large fonts, full screen.

Each preset only sets controls and shows a short text; the numbers on screen are the
app's ordinary fits and rankings, so a class sees what a researcher would.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import viser

if TYPE_CHECKING:
    from .session import Session

SAMPLE_DIR = Path(__file__).resolve().parent.parent / "sample_data"
LARGE_FONT_CSS = "<style>html { font-size: 125% !important; }</style>"

PRESETS: dict[str, str] = {
    "1 · Effective and recovery strokes": (
        "**Effective and recovery strokes.** Watch the blue chain at a quarter beat per second. "
        "In the *effective* stroke the cilium is nearly straight and sweeps through the fluid; "
        "in the *recovery* stroke it bends and creeps back close to the wall, so it pushes less "
        "fluid back. The orange chain is the model run forward from the fitted stiffness and "
        "equilibria: where the two part, the model misses the beat. Move *Phase* to stop at a moment."
    ),
    "2 · Stress and relaxation waves": (
        "**Stress and relaxation waves.** Open *Maps* in the figures panel. Each rod's stiffness "
        "c_i(t) rises (stress) and drops once (relaxation), when that hinge's angle peaks; the "
        "drop comes later for rods further from the base, so it travels along the cilium as a wave. "
        "The dotted line is the phase shown in 3D; *Lines* shows c_i(t) of a few rods on a log axis "
        "(the paper's Fig. 8)."
    ),
    "3 · What if the stiffness were constant?": (
        "**What if the stiffness were constant?** The control law is now *smooth*: one constant "
        "stiffness per rod and a slowly varying equilibrium. Compare mean K (status line) and the "
        "*History* figure with the free law of step 2: a constant stiffness cannot reproduce the "
        "beat as well, which is the paper's argument for a stiffness that changes through the cycle."
    ),
    "4 · Hidden-effect exercise": (
        "**Hidden-effect exercise.** This beat was simulated with a hidden physical effect (or none). "
        "Open *Effects* and press *Rank effects*: which missing physics explains most of the error "
        "on beats the model did not see? Add it and watch the error fall. Then press *Reveal the answer*."
    ),
}


class Teacher:
    """The Teach tab of one session."""

    def __init__(self, session: Session) -> None:
        self.session = session
        gui = session.client.gui
        self.text = gui.add_markdown(
            "Presets for a class, in the order of the paper's story. Each sets the controls and "
            "explains what to look at."
        )
        self.buttons: dict[str, viser.GuiButtonHandle] = {}
        for name in PRESETS:
            button = gui.add_button(name, icon=viser.Icon.PRESENTATION)
            button.on_click(lambda _, n=name: self.preset(n))
            self.buttons[name] = button
        self.reveal = gui.add_button("Reveal the answer", icon=viser.Icon.EYE, visible=False)
        self.reveal.on_click(lambda _: self.show_answer())
        self.large = gui.add_checkbox("Large fonts", False, hint="Bigger text in the panels and figures")
        self.large.on_update(lambda _: self.set_large(bool(self.large.value)))
        self.fullscreen = gui.add_button("Full-screen 3D view", icon=viser.Icon.MAXIMIZE,
                                         hint="Fold the panels away; their title bars bring them back.")
        self.fullscreen.on_click(lambda _: session.full_screen())
        self.answer_file: Path | None = None

    def preset(self, name: str) -> None:
        s = self.session
        self.text.content = PRESETS[name]
        self.reveal.visible = False
        if name.startswith("1"):
            s.ensure_sample()
            s.set_view(colour="chain colour", speed=0.25, play=True)
        elif name.startswith("2"):
            s.ensure_sample()
            s.set_controls(control="free")
            s.set_view(colour="chain colour", speed=0.25, play=False)
        elif name.startswith("3"):
            s.ensure_sample()
            s.set_controls(control="smooth")
            s.set_view(colour="K_i (whole beat)", speed=0.25, play=True)
        else:
            path = self._next_hidden()
            self.answer_file = path.with_suffix(".json")
            s.load_file(path)
            s.set_controls(control="smooth")
            s.set_view(colour="force residual (now)", speed=0.25, play=False)
            self.reveal.visible = self.answer_file.exists()

    def _next_hidden(self) -> Path:
        files = sorted(SAMPLE_DIR.glob("hidden_*.csv"))
        current = self.answer_file.with_suffix(".csv") if self.answer_file else None
        k = (files.index(current) + 1) % len(files) if current in files else 0
        return files[k]

    def show_answer(self) -> None:
        if self.answer_file is None or not self.answer_file.exists():
            return
        truth = json.loads(self.answer_file.read_text(encoding="utf-8"))
        effect = truth.get("effect") or "none"
        coefs = ", ".join(f"{k} = {v:g}" for k, v in (truth.get("coefficients") or {}).items())
        self.text.content += (
            f"\n\n**Answer:** the hidden effect of *{self.answer_file.stem}* is **{effect}**"
            + (f" ({coefs})" if coefs else "") + f"; {truth.get('noise_deg', '?')}° of tracing noise was added."
        )

    def set_large(self, on: bool) -> None:
        s = self.session
        s.font = 19 if on else 13
        s.gui.style.content = LARGE_FONT_CSS if on else ""
        s.redraw_figures()
