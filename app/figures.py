"""Plotly figures of a fit: rod × phase maps with colour bars, line plots with legends.

Only arrangement happens here (which array goes on which axis, labels, hover text);
every number drawn comes from ``cilia_core``. Figures are shown with viser's
``add_plotly`` (plotly.js ships inside the ``plotly`` package, so it works offline),
and each one can be enlarged to a modal with viser's expand button.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import plotly.graph_objects as go

from .scene import MEASURED_RGB, SIMULATED_RGB

LINE_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#8c564b", "#e377c2")
PHASE_AXIS = "phase t (fraction of the beat)"
CURSOR = "#111111"


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def _layout(title: str, *, font: int, x_title: str, y_title: str, **extra: Any) -> dict[str, Any]:
    """A layout whose margins grow to fit every label (nothing clipped)."""
    return {
        "title": {"text": title, "x": 0.01, "xanchor": "left", "font": {"size": font + 2}},
        "font": {"size": font},
        "margin": {"l": 10, "r": 10, "t": 40 + font, "b": 10},
        "xaxis": {"title": {"text": x_title}, "automargin": True},
        "yaxis": {"title": {"text": y_title}, "automargin": True},
        "paper_bgcolor": "white",
        "plot_bgcolor": "white",
        "legend": {"orientation": "h", "y": -0.25, "yanchor": "top"},
        **extra,
    }


def _cursor(phase: float | None) -> list[dict[str, Any]]:
    """A vertical line at the phase the 3D view shows (the link between the views)."""
    if phase is None:
        return []
    return [{"type": "line", "xref": "x", "yref": "paper", "x0": phase, "x1": phase, "y0": 0, "y1": 1,
             "line": {"color": CURSOR, "width": 2, "dash": "dot"}, "name": "phase"}]


def _rods_axis(n: int) -> dict[str, Any]:
    return {"title": {"text": "rod i (1 = base)"}, "automargin": True, "dtick": 1 if n <= 12 else 2,
            "autorange": "reversed"}


def heatmap(
    z: np.ndarray,
    x: np.ndarray,
    *,
    title: str,
    quantity: str,
    unit: str,
    phase: float | None,
    font: int = 13,
    diverging: bool = False,
    log: bool = False,
) -> go.Figure:
    """One rod × phase map: ``z`` has shape (rods, phases); colour bar and hover values.

    With ``log`` the colour is log10 of a positive quantity (stiffness spans decades
    along the cilium) while the colour bar and hover show the values themselves.
    """
    z = np.asarray(z, float)
    n = z.shape[0]
    rods = np.arange(1, n + 1)
    shown = z
    bar: dict[str, Any] = {"title": {"text": f"{quantity}<br>({unit})" if unit else quantity, "side": "right"}}
    if log:
        shown = np.log10(np.where(z > 0, z, np.nan))
        finite = shown[np.isfinite(shown)]
        if finite.size:
            ticks = np.arange(np.floor(finite.min()), np.ceil(finite.max()) + 1)
            bar.update(tickvals=ticks.tolist(), ticktext=[f"1e{int(k)}" for k in ticks])
    # float32 arrays travel as compact binary (plotly ≥ 6); NaN cells stay empty.
    trace: dict[str, Any] = {
        "z": shown.astype(np.float32),
        "x": np.asarray(x, np.float32),
        "y": rods,
        "hovertemplate": f"rod %{{y}}<br>phase %{{x:.3f}}<br>{quantity} = %{{z:.4g}} {unit}<extra></extra>",
        "colorbar": bar,
    }
    if log:  # hover shows c itself, not its log
        trace["customdata"] = z.astype(np.float32)
        trace["hovertemplate"] = trace["hovertemplate"].replace("%{z:.4g}", "%{customdata:.4g}")
    if diverging:
        trace.update(colorscale="RdBu", reversescale=True, zmid=0.0)
    else:
        trace.update(colorscale="Viridis")
    lay = _layout(title, font=font, x_title=PHASE_AXIS, y_title="rod i", shapes=_cursor(phase))
    lay["yaxis"] = _rods_axis(n)
    lay["xaxis"]["range"] = [0, 1]
    return _figure([{"type": "heatmap", **trace}], lay)


def _figure(data: list[dict[str, Any]], layout: dict[str, Any]) -> go.Figure:
    """One Figure from plain dicts: validated once (update_* calls cost 4× more)."""
    return go.Figure({"data": data, "layout": layout})


def _interval_x(n_intervals: int) -> np.ndarray:
    return (np.arange(n_intervals) + 0.5) / n_intervals


def stiffness_map(result: Any, *, phase: float | None = None, font: int = 13) -> go.Figure:
    return heatmap(np.asarray(result.c).T, _interval_x(result.c.shape[0]), title="Stiffness c_i(t)",
                   quantity="c", unit="model units", phase=phase, font=font, log=True)


def psi0_map(result: Any, *, phase: float | None = None, font: int = 13) -> go.Figure:
    return heatmap(np.asarray(result.psi0).T, _interval_x(result.psi0.shape[0]), title="Equilibrium angle ψ⁰_i(t)",
                   quantity="ψ⁰", unit="rad", phase=phase, font=font, diverging=True)


def residual_map(result: Any, *, phase: float | None = None, font: int = 13) -> go.Figure:
    return heatmap(np.asarray(result.residual).T, result.t, title="Force residual q_model − q_rel",
                   quantity="residual", unit="model units", phase=phase, font=font, diverging=True)


def angle_error_map(result: Any, *, phase: float | None = None, font: int = 13) -> go.Figure:
    """Simulated minus measured angle, in degrees (NaN where the fit was not verified)."""
    err = np.degrees(np.asarray(result.phi_sim, float) - np.asarray(result.phi_smooth, float))
    return heatmap(err.T, result.t, title="Angle error φ_simulated − φ_measured",
                   quantity="angle error", unit="deg", phase=phase, font=font, diverging=True)


def phi_lines(result: Any, rod: int, *, phase: float | None = None, font: int = 13) -> go.Figure:
    """φ_rod(t): smoothed measurement, the frames it came from, and the simulation."""
    k = int(np.clip(rod, 1, result.phi_smooth.shape[1])) - 1
    t = np.asarray(result.t, float)
    data = [
        {"type": "scatter", "x": np.asarray(result.frames_phase, np.float32), "y": np.asarray(result.phi_frames)[:, k],
         "mode": "markers", "name": "measured frames", "marker": {"size": 4, "color": "#888888"}},
        {"type": "scatter", "x": t, "y": result.phi_smooth[:, k], "name": "measured (smoothed)",
         "line": {"color": _hex(MEASURED_RGB), "width": 2.5}},
        {"type": "scatter", "x": t, "y": result.phi_sim[:, k], "name": "simulated",
         "line": {"color": _hex(SIMULATED_RGB), "width": 2.5, "dash": "dash"}},
    ]
    lay = _layout(f"Rod {k + 1}: measured vs simulated", font=font, x_title=PHASE_AXIS, y_title="φ (rad)",
                  shapes=_cursor(phase))
    lay["xaxis"]["range"] = [0, 1]
    return _figure(data, lay)


def stiffness_lines(result: Any, rods: Sequence[int], *, phase: float | None = None, font: int = 13) -> go.Figure:
    """c_i(t) of chosen rods as steps on a log axis (paper Fig. 8); rods are 1-based and valid."""
    c = np.asarray(result.c, float)
    n_int = c.shape[0]
    edges = np.arange(n_int + 1) / n_int
    data = []
    for i, r in enumerate(rods):
        y = np.append(c[:, r - 1], c[-1, r - 1])
        data.append({"type": "scatter", "x": edges, "y": np.where(y > 0, y, np.nan), "name": f"rod {r}",
                     "line": {"color": LINE_COLOURS[i % len(LINE_COLOURS)], "width": 2, "shape": "hv"},
                     "hovertemplate": f"rod {r}<br>phase %{{x:.3f}}<br>c = %{{y:.4g}}<extra></extra>"})
    lay = _layout("Stiffness waves c_i(t)", font=font, x_title=PHASE_AXIS, y_title="stiffness c (model units, log)",
                  shapes=_cursor(phase))
    lay["yaxis"].update(type="log", exponentformat="power")
    lay["xaxis"]["range"] = [0, 1]
    return _figure(data, lay)


def k_per_rod(result: Any, *, font: int = 13) -> go.Figure:
    """K_i, the verification error of each rod, on a log axis."""
    k = np.asarray(result.K, float)
    data = [{"type": "scatter", "x": np.arange(1, k.size + 1), "y": np.where(k > 0, k, np.nan),
             "mode": "lines+markers", "name": "K_i", "line": {"color": _hex(SIMULATED_RGB), "width": 2},
             "hovertemplate": "rod %{x}<br>K = %{y:.3g}<extra></extra>"}]
    lay = _layout("Verification error K_i per rod", font=font, x_title="rod i (1 = base)",
                  y_title="K_i = ∫(φ − φ̃)² dt (rad²)", showlegend=False)
    lay["yaxis"].update(type="log", exponentformat="power")
    lay["xaxis"]["dtick"] = 1 if k.size <= 12 else 2
    return _figure(data, lay)


def history_plot(
    labels: Sequence[str], values: Sequence[float], *, title: str, y_title: str, log: bool, font: int = 13
) -> go.Figure:
    """An error after each change, numbered, with the change named on hover."""
    x = np.arange(1, len(values) + 1)
    y = np.asarray(values, float)
    data = [{"type": "scatter", "x": x, "y": y, "mode": "lines+markers", "name": y_title, "text": list(labels),
             "line": {"color": "#222222", "width": 2}, "hovertemplate": "#%{x}: %{text}<br>%{y:.4g}<extra></extra>"}]
    lay = _layout(title, font=font, x_title="change #", y_title=y_title, showlegend=False)
    lay["xaxis"]["dtick"] = 1
    if log:
        lay["yaxis"].update(type="log", exponentformat="power")
    return _figure(data, lay)
