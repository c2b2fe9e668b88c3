"""Help text: one short markdown per control (shown in the GUI), longer pages in ``static/``."""

from __future__ import annotations

import re
from pathlib import Path

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"

CONTROLS: dict[str, str] = {
    "N": "**N, rods.** The cilium is cut into N equal rigid rods joined by hinges. "
    "More rods follow a curved beat more closely but give more unknowns per interval.",
    "L": "**L, intervals.** Stiffness c and equilibrium angle ψ⁰ are constant on each "
    "of L equal parts of the cycle. Large L fits almost anything; small L tests the "
    "force law.",
    "b": "**b, damping.** Viscous moment −b ψ̇ at every hinge (the paper uses b = 5000). "
    "It acts on *relative* rotation only.",
    "C": "**C, stiffness bound.** Upper limit 0 ≤ c ≤ C. 0 here means no bound.",
    "smoothing": "**Smoothing.** Strength λ of the periodic smoothing spline fitted to "
    "the measured angles before differentiation. *Auto* chooses λ by generalised "
    "cross-validation.",
    "control": "**Control law.** *free*: c and ψ⁰ free on each of the L intervals "
    "(paper eq. 7: c rises through the cycle and drops once, when ψ_i peaks). *smooth*: "
    "a constant c_i per rod and a ψ⁰_i(t) of a few harmonics — far fewer parameters, so "
    "missing physics shows in the error instead of being absorbed.",
    "M": "**M harmonics.** The smooth law's size: each ψ⁰_i(t) is a Fourier series of M "
    "harmonics (2 by default). More harmonics follow the beat more closely and can absorb "
    "missing physics; the *Effects* tab's ranking chooses its own M. Only the smooth law "
    "has it.",
    "effects": "**Effects.** Extra physics added to the force law; each adds a few "
    "global coefficients. See the *Effects* tab for what each one explains.",
    "colour": "**Colour rods.** Colour the simulated chain by its error K_i over the "
    "whole beat, or by the force residual at the current phase, to see where the model "
    "fails.",
    "playback": "**Playback.** Blue: the measured beat (smoothed). Orange: the chain "
    "simulated forward from the fitted c and ψ⁰. Speed is in beats per second.",
    "upload": "**Upload a trace.** Any format the core reads (angle table CSV, traced "
    "points, …). A file that cannot be read leaves the current trace and fit in place.",
    "download": "**Downloads.** The fit as JSON (everything) or as one long CSV table "
    "(quantity, rod, phase, value), and one beat as a standalone HTML file that opens "
    "offline.",
}


def long_help() -> str:
    """The longer help page from ``static/help.md``, minus image lines (drawn apart)."""
    path = STATIC_DIR / "help.md"
    if not path.exists():
        return ""
    lines = path.read_text(encoding="utf-8").splitlines()
    return "\n".join(line for line in lines if not line.startswith("!["))


def figure_svg() -> str:
    """The chain sketch from ``static/chain.svg`` as inline HTML (viser cannot fetch files)."""
    path = STATIC_DIR / "chain.svg"
    return path.read_text(encoding="utf-8") if path.exists() else ""


def plain(text: str) -> str:
    """Markdown emphasis removed: viser shows tooltips as plain text."""
    return re.sub(r"\*{1,2}([^*]+)\*{1,2}", r"\1", text).strip()


def hint(key: str) -> str:
    """The tooltip of a control: its help text without markdown."""
    return plain(CONTROLS[key])
