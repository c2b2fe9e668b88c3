"""Check every value a browser sends before the app uses it.

Viser casts a GUI message to the control's type but enforces neither a slider's min
and max nor finiteness, and a crafted message can even move a control's own ``min``
and ``max``. So the ranges live here, fixed, and each function either returns a value
that is safe to use or raises :class:`~cilia_core.errors.CiliaInputError` naming the
control; the session shows that as a notification and keeps its last good settings.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

from cilia_core.errors import CiliaInputError
from cilia_core.pipeline import MAX_RODS

from .fitting import FitParams, control_laws

#: Ranges of the controls (the sliders' own min and max, which viser does not enforce).
N_RODS_RANGE = (2, MAX_RODS)
N_INTERVALS_RANGE = (2, 250)
DAMPING_RANGE = (1e-12, 1e12)
STIFFNESS_MAX_RANGE = (0.0, 1e15)  # 0 = no bound
SMOOTHING_LOG_RANGE = (-12.0, 2.0)
N_HARMONICS_RANGE = (1, 12)  # the smooth law's M; the core takes up to 50, the slider 12
SPEED_RANGE = (0.05, 3.0)
FPS_RANGE = (0.0, 1e7)  # 0 = from the file
PIXEL_SIZE_RANGE = (0.0, 1e4)  # µm per pixel; 0 = none


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:39] + "…"


def number(control: str, value: Any, lo: float, hi: float) -> float:
    """``value`` as a finite float in [lo, hi], or an error naming ``control``."""
    try:  # numbers only: viser sends floats and ints, a string or a bool is crafted
        v = math.nan if isinstance(value, bool | str | bytes) else float(value)
    except (TypeError, ValueError, OverflowError):
        v = math.nan
    if not (math.isfinite(v) and lo <= v <= hi):
        raise CiliaInputError(f"{control}: {_show(value)} is not a number in {lo:g}…{hi:g}; the value was refused")
    return v


def whole(control: str, value: Any, lo: int, hi: int) -> int:
    """``value`` as a whole number in [lo, hi] (a float like 7.0 is accepted)."""
    v = number(control, value, lo, hi)
    if v != int(v):
        raise CiliaInputError(f"{control}: {_show(value)} is not a whole number; the value was refused")
    return int(v)


def flag(control: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise CiliaInputError(f"{control}: {_show(value)} is not on/off; the value was refused")
    return value


def choice(control: str, value: Any, options: Iterable[str]) -> str:
    opts = tuple(options)
    if not isinstance(value, str) or value not in opts:
        raise CiliaInputError(f"{control}: {_show(value)} is not one of {', '.join(opts)}; the value was refused")
    return value


def fit_settings(
    *,
    n_rods: Any,
    n_intervals: Any,
    damping: Any,
    stiffness_max: Any,
    smoothing_auto: Any,
    smoothing_log: Any,
    control: Any,
    effects: Mapping[str, Any],
    n_harmonics: Any = 2,
) -> FitParams:
    """The raw values of the Model controls → checked :class:`FitParams`."""
    c = number("C bound", stiffness_max, *STIFFNESS_MAX_RANGE)
    auto = flag("Smoothing auto", smoothing_auto)
    log_lam = number("log10 λ", smoothing_log, *SMOOTHING_LOG_RANGE)
    return FitParams(
        n_rods=whole("N rods", n_rods, *N_RODS_RANGE),
        n_intervals=whole("L intervals", n_intervals, *N_INTERVALS_RANGE),
        damping=number("b damping", damping, *DAMPING_RANGE),
        stiffness_max=math.inf if c == 0 else c,
        smoothing=None if auto else 10.0**log_lam,
        control=choice("Control law", control, control_laws()),  # type: ignore[arg-type]
        effects=tuple(name for name, on in effects.items() if flag(f"effect {name}", on)),
        n_harmonics=whole("M harmonics", n_harmonics, *N_HARMONICS_RANGE),
    )


def phase(value: Any) -> float:
    """A phase of the beat, wrapped into [0, 1)."""
    return number("Phase", value, -1e6, 1e6) % 1.0


def speed(value: Any) -> float:
    return number("Speed", value, *SPEED_RANGE)


def rod(value: Any, n_rods: int) -> int:
    """A rod number for the plots, clamped into 1…N (rod 1 if it is not a number).

    Forgiving on purpose: it is read on every redraw after a fit, so refusing would
    keep every later fit off the screen.
    """
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        return 1
    if not math.isfinite(v):
        return 1
    return int(min(max(round(v), 1), max(1, n_rods)))


def upload_options(fps: Any, pixel_size: Any) -> tuple[float | None, float | None]:
    """The Data tab's fps and pixel size; 0 means "take it from the file" (None)."""
    f = number("fps", fps, *FPS_RANGE)
    p = number("µm per pixel", pixel_size, *PIXEL_SIZE_RANGE)
    return (f if f > 0 else None), (p if p > 0 else None)
