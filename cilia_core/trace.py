"""A beat as absolute rod angles over time, and the checks every trace must pass."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CiliaInputError


@dataclass(frozen=True)
class Trace:
    """Absolute angles φ_i(t) of an N-rod chain, rod 1 at the base.

    ``time`` is in seconds and strictly increasing; ``phi`` has shape (frames, N) in
    radians, measured from the wall normal. ``period`` (seconds) is known when the
    source states it; otherwise :func:`cilia_core.estimate_period` finds it.
    """

    time: np.ndarray
    phi: np.ndarray
    period: float | None = None
    source: str = ""
    meta: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    @property
    def n_frames(self) -> int:
        return int(self.phi.shape[0])

    @property
    def n_rods(self) -> int:
        return int(self.phi.shape[1])


def make_trace(
    time: np.ndarray,
    phi: np.ndarray,
    *,
    period: float | None = None,
    source: str = "",
    meta: dict | None = None,
    warnings: tuple[str, ...] = (),
) -> Trace:
    """Validate and build a :class:`Trace`; every failure names the problem."""
    where = f"{source}: " if source else ""
    time = np.asarray(time, dtype=float)
    phi = np.asarray(phi, dtype=float)
    if phi.ndim == 1:
        phi = phi[:, None]
    if time.ndim != 1 or phi.ndim != 2 or phi.shape[0] != time.shape[0]:
        raise CiliaInputError(
            f"{where}time has shape {time.shape} but angles have shape {phi.shape}; "
            "expected time (frames,) and angles (frames, rods)"
        )
    if phi.shape[1] < 1:
        raise CiliaInputError(f"{where}no angle columns (phi_1 … phi_N) found")
    if time.shape[0] < 2:
        raise CiliaInputError(
            f"{where}only {time.shape[0]} frame(s); a beat needs at least 3 frames"
        )
    bad_t = ~np.isfinite(time)
    if bad_t.any():
        raise CiliaInputError(f"{where}time is NaN or infinite at row {int(np.argmax(bad_t)) + 1}")
    bad = ~np.isfinite(phi)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise CiliaInputError(
            f"{where}angle phi_{c + 1} is NaN or infinite at row {r + 1} (time {time[r]:g} s)"
        )
    dt = np.diff(time)
    if (dt <= 0).any():
        k = int(np.argmax(dt <= 0))
        kind = "repeats" if dt[k] == 0 else "decreases"
        raise CiliaInputError(
            f"{where}time is not increasing: it {kind} at row {k + 2} "
            f"({time[k]:g} s then {time[k + 1]:g} s)"
        )
    if period is not None and not (np.isfinite(period) and period > 0):
        raise CiliaInputError(f"{where}period must be a positive number of seconds, got {period}")
    return Trace(
        time=time,
        phi=phi,
        period=None if period is None else float(period),
        source=source,
        meta=dict(meta or {}),
        warnings=tuple(warnings),
    )


def read_angle_table(path: str | Path, *, period: float | None = None) -> Trace:
    """Read a CSV with a ``time`` column (seconds) and ``phi_1 … phi_N`` (radians)."""
    import pandas as pd

    path = Path(path)
    try:
        df = pd.read_csv(path)
    except Exception as exc:  # pandas raises many types; the user needs the file name
        raise CiliaInputError(f"{path}: cannot be read as CSV ({exc})") from None
    return angle_table_from_frame(df, source=str(path), period=period)


def angle_table_from_frame(df, *, source: str = "", period: float | None = None) -> Trace:
    """Build a trace from a DataFrame with ``time`` and ``phi_1 … phi_N`` columns."""
    import pandas as pd

    where = f"{source}: " if source else ""
    cols = [str(c).strip() for c in df.columns]
    df = df.set_axis(cols, axis=1)
    if "time" not in cols:
        raise CiliaInputError(f"{where}missing column 'time' (found: {', '.join(cols)})")
    phi_cols = sorted(
        (c for c in cols if c.startswith("phi_") and c[4:].isdigit()), key=lambda c: int(c[4:])
    )
    if not phi_cols:
        raise CiliaInputError(f"{where}no angle columns phi_1 … phi_N (found: {', '.join(cols)})")
    expected = [f"phi_{k}" for k in range(1, len(phi_cols) + 1)]
    if phi_cols != expected:
        missing = sorted(set(expected) - set(phi_cols), key=lambda c: int(c[4:]))
        raise CiliaInputError(
            f"{where}missing column {missing[0]} (angle columns must be phi_1 … phi_N)"
        )
    for c in ["time", *phi_cols]:
        col = pd.to_numeric(df[c], errors="coerce")
        bad = col.isna() & df[c].notna()
        if bad.any():
            row = int(np.argmax(bad.to_numpy()))
            raise CiliaInputError(
                f"{where}column '{c}' is not numeric: row {row + 2} holds {df[c].iloc[row]!r}"
            )
        df[c] = col
    return make_trace(
        df["time"].to_numpy(float), df[phi_cols].to_numpy(float), period=period, source=source
    )
