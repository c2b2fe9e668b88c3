"""The ``angle-table`` layout: ``time, phi_1 … phi_N`` in radians, read as one float block."""

from __future__ import annotations

import numpy as np

from ..chain import resample_chain
from ..errors import CiliaInputError
from ..polyline import unwrap_angles
from ..trace import Trace, make_trace
from ._shared import timebase
from .assemble import finish
from .table import Table, numeric


def _angle_block(table: Table, phi_cols: list[str]) -> np.ndarray:
    """The angle columns in rod order: a view of the table when they are in order already."""
    idx = [table.columns.index(c) for c in phi_cols]
    if idx == list(range(idx[0], idx[0] + len(idx))):
        return table.values[:, idx[0] : idx[0] + len(idx)]
    return table.values[:, idx]


def _ordered_angle_columns(found: list[str], where: str) -> list[str]:
    """``phi_1 … phi_N`` in order, or the message of :func:`cilia_core.trace.angle_table_from_frame`."""
    if "time" not in found:
        raise CiliaInputError(f"{where}missing column 'time' (found: {', '.join(found)})")
    phi_cols = sorted((c for c in found if c.startswith("phi_") and c[4:].isdigit()), key=lambda c: int(c[4:]))
    expected = [f"phi_{k}" for k in range(1, len(phi_cols) + 1)]
    if phi_cols != expected:
        missing = sorted(set(expected) - set(phi_cols), key=lambda c: int(c[4:]))
        raise CiliaInputError(f"{where}missing column {missing[0]} (angle columns must be phi_1 … phi_N)")
    return phi_cols


def angle_trace(
    table: Table,
    *,
    n_rods: int | None,
    period: float | None,
    ignored: list[str],
    warn: list[str],
    time_unit: str | None = None,
    fps: float | None = None,
) -> Trace:
    """An angle table as a trace (resampled to ``n_rods`` rods if that differs from the file's N)."""
    src = table.source
    cols = table.columns
    phi_cols = [c for c in cols if c.startswith("phi_") and c[4:].isdigit()]
    data = {c: numeric(table, c) for c in ["time", *phi_cols] if c in cols}
    if "time" in data:
        t = data["time"]
        dup = np.flatnonzero(np.diff(t) == 0)
        if dup.size:
            i = int(dup[0])
            raise CiliaInputError(
                f"{src}, line {table.lines[i + 1]}: time {t[i]:g} repeats line "
                f"{table.lines[i]}; duplicate frame?"
            )
        back = np.flatnonzero(np.diff(t) < 0)
        if back.size:
            i = int(back[0])
            raise CiliaInputError(
                f"{src}, line {table.lines[i + 1]}: time goes back from {t[i]:g} to "
                f"{t[i + 1]:g}; rows must be in time order"
            )
    fps_source, unit = "from time", "s"
    if "time" in data and time_unit in ("ms", "frames"):
        data["time"], _, unit, fps_source = timebase(
            data["time"], time_unit=time_unit, integer=True, fps=fps, source=src, warn=warn)
    ordered = _ordered_angle_columns(list(data), f"{src}: ")
    base = make_trace(data["time"], _angle_block(table, ordered), source=src, period=None)
    del data
    biggest = max(float(base.phi.max()), -float(base.phi.min()))  # |φ|.max() without a copy
    if biggest > 4 * np.pi:
        raise CiliaInputError(f"{src}: angles reach {biggest:.3g}; they must be radians (degrees?)")
    for name in ignored:
        warn.append(f"{src}: {name} is ignored for an angle table (angles are already in rad "
                    "from the wall normal)")
    n_file = base.n_rods
    phi = base.phi
    if n_rods is not None and n_rods != n_file:
        phi = resample_chain(phi, n_rods)
    phi = unwrap_angles(phi)
    n = phi.shape[1]
    meta = {
        "format": "angle-table",
        "n_rods": n,
        "n_rods_file": n_file,
        "units": "rod lengths",
        "pixel_size_um": None,
        "fps": float(1.0 / np.median(np.diff(base.time))),
        "fps_source": fps_source,
        "time_unit": unit,
        "y_axis": "up",
        "wall_angle": 0.0,
        "wall_angle_source": "file",
        "length": float(n_file),
        "length_um": None,
        "rod_length_um": None,
    }
    time = np.array(base.time)  # a copy: a view would keep the file's whole block alive
    del base
    table.release()  # the file's float block goes once the angles are unwrapped
    return finish(time, phi, source=src, period=period, meta=meta, warn=warn)
