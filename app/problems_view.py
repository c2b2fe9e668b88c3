"""How a fit's ``ok`` / ``problems`` and units are shown in the app (text only, no numerics).

Kept apart from :mod:`app.session` so the session only places these strings. The words
and thresholds come from :mod:`cilia_core.problems`; units from docs/model.md §2.
"""

from __future__ import annotations

import html
import io
import tempfile
import zipfile
from pathlib import Path
from typing import Any

#: Shown beside the model parameters: what b and c are measured in.
UNITS_NOTE = (
    "<small>b, c and effect coefficients are dimensionless: per rod mass and length, "
    "per beat period (c in m ℓ²/T² per rad, b in m ℓ²/T); see docs/model.md §2.</small>"
)

TIME_UNITS = ("auto", "s", "ms", "frames")


def time_unit_option(value: str) -> str | None:
    """The GUI's time-unit choice as :func:`cilia_core.load_trace` takes it."""
    return None if value == "auto" else value


def period_text(result: Any) -> str:
    """The period with its real unit ("frames" when no fps was known)."""
    if getattr(result, "time_unit", "s") == "frames":
        return f"period {result.period:.4g} frames"
    return f"period {result.period * 1e3:.4g} ms"


def status_suffix(result: Any) -> str:
    """A coloured " · ok" or " · N problems: kinds" for the status line."""
    problems = list(getattr(result, "problems", []))
    if not problems:
        return ' · <span style="color:#2b8a3e">ok</span>'
    kinds = ", ".join(html.escape(p.kind) for p in problems)
    n = len(problems)
    return (f' · <span style="color:#c92a2a"><b>{n} problem{"s" if n > 1 else ""}</b>: '
            f"{kinds}</span>")


def problems_markdown(result: Any) -> str:
    """Every problem and note in full, for the Data tab."""
    if result is None:
        return ""
    problems = list(getattr(result, "problems", []))
    lines = [f"**Fit:** {period_text(result)} · "
             + ("ok: no problems found" if not problems else f"**not ok** ({len(problems)})")]
    lines += [f"- ⚠ `{p.kind}`: {html.escape(p.message)}" for p in problems]
    lines += [f"- note: {html.escape(n)}" for n in getattr(result, "notes", [])]
    return "\n".join(lines)


def diagnosis_problems(diagnosis: Any) -> str:
    """A diagnosis' ok / problems, coloured like a fit's in the status line, in full."""
    problems = list(getattr(diagnosis, "problems", []))
    if not problems:
        return '<span style="color:#2b8a3e">Diagnosis ok: no problems found.</span>'
    n = len(problems)
    head = f'<span style="color:#c92a2a"><b>Diagnosis not ok: {n} problem{"s" if n > 1 else ""}</b></span>'
    return "\n".join([head, *(f"- ⚠ `{p.kind}`: {html.escape(p.message)}" for p in problems)])


def fourier_zip(result: Any, stem: str) -> bytes:
    """The Fourier coefficient tables (cilia_core.fourier) of the fit, zipped."""
    from cilia_core.fourier import fourier_beat

    fb = fourier_beat(result)
    buf = io.BytesIO()
    with tempfile.TemporaryDirectory(prefix="cilia-fourier-") as tmp:
        paths = fb.write(tmp, prefix=stem)
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for p in paths:
                zf.write(p, arcname=Path(p).name)
    return buf.getvalue()
