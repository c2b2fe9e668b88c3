"""Turn a ``FitResult`` into what the GUI draws: uPlot series and heat-map images.

Only arrangement and colouring happens here (picking columns, repeating pixels for
step lines and maps); every number shown comes from ``cilia_core``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import viser.uplot as uplot

from .scene import MEASURED_RGB, SIMULATED_RGB, colormap, diverging

MAP_WIDTH = 320
"""Pixel width of the rod × phase maps."""

LINE_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#8c564b", "#e377c2")


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def _x_scale() -> dict[str, uplot.Scale]:
    return {"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)}


def _axes(x_label: str, y_label: str) -> tuple[uplot.Axis, ...]:
    return (uplot.Axis(label=x_label), uplot.Axis(label=y_label, size=60))


def phi_plot(result: Any, rod: int) -> dict[str, Any]:
    """φ_rod(t): smoothed measurement against forward simulation (rod is 1-based)."""
    k = int(np.clip(rod, 1, result.phi_smooth.shape[1])) - 1
    sim = result.phi_sim[:, k]
    data = (np.asarray(result.t, float), result.phi_smooth[:, k], sim)
    series = (
        uplot.Series(label="phase"),
        uplot.Series(label=f"φ{k + 1} measured", stroke=_hex(MEASURED_RGB), width=2),
        uplot.Series(label=f"φ{k + 1} simulated", stroke=_hex(SIMULATED_RGB), width=2, dash=(6, 3)),
    )
    return {
        "data": data,
        "series": series,
        "scales": _x_scale(),
        "axes": _axes("phase t", "φ (rad)"),
        "title": f"Rod {k + 1}: measured vs simulated",
    }


def stiffness_lines(result: Any, rods: list[int]) -> dict[str, Any]:
    """c_i(t) of chosen rods as step lines (piecewise constant on L intervals)."""
    c = np.asarray(result.c, float)
    n_int, n_rods = c.shape
    rods = [r for r in rods if 1 <= r <= n_rods] or [1]
    edges = np.arange(n_int + 1) / n_int
    x = np.repeat(edges, 2)[1:-1]  # each interval drawn as a flat segment
    data = (x, *[np.repeat(c[:, r - 1], 2) for r in rods])
    series = (
        uplot.Series(label="phase"),
        *[uplot.Series(label=f"c{r}", stroke=LINE_COLOURS[i % len(LINE_COLOURS)], width=2) for i, r in enumerate(rods)],
    )
    return {
        "data": data,
        "series": series,
        "scales": _x_scale(),
        "axes": _axes("phase t", "stiffness c"),
        "title": "Stiffness waves c_i(t)",
    }


def _log10(values: np.ndarray) -> np.ndarray:
    # uPlot's own log axis labels small numbers as "0"; plotting log10 keeps labels honest.
    v = np.asarray(values, float)
    return np.log10(np.where(v > 0, v, np.nan))


def k_per_rod(result: Any) -> dict[str, Any]:
    """log10 K_i, the verification error of each rod."""
    k = np.asarray(result.K, float)
    data = (np.arange(1, k.size + 1, dtype=float), _log10(k))
    series = (
        uplot.Series(label="rod"),
        uplot.Series(
            label="log10 K_i",
            stroke=_hex(SIMULATED_RGB),
            width=2,
            points=uplot.Series_Points(show=True, size=6),
        ),
    )
    return {
        "data": data,
        "series": series,
        "scales": _x_scale(),
        "axes": (uplot.Axis(label="rod i", incrs=_COUNT_INCRS), uplot.Axis(label="log10 K_i", size=60)),
        "title": "Verification error K_i per rod",
    }


_COUNT_INCRS = (1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)


def error_history(
    errors: list[float],
    *,
    title: str = "Fit error after each change",
    label: str = "mean K",
    log: bool = True,
) -> dict[str, Any]:
    """Error after each change in this session, so the user watches it fall."""
    y = np.asarray(errors, float) if errors else np.array([np.nan])
    x = np.arange(1, y.size + 1, dtype=float)
    if y.size == 1:  # uPlot needs two points to draw a scale
        x, y = np.array([1.0, 1.0001]), np.repeat(y, 2)
    name = f"log10 {label}" if log else label
    series = (
        uplot.Series(label="change"),
        uplot.Series(
            label=name,
            stroke="#222222",
            width=2,
            points=uplot.Series_Points(show=True, size=7),
        ),
    )
    return {
        "data": (x, _log10(y) if log else y),
        "series": series,
        "scales": _x_scale(),
        "axes": (uplot.Axis(label="change #", incrs=_COUNT_INCRS), uplot.Axis(label=name, size=60)),
        "title": title,
    }


def _upscale(rgb: np.ndarray, *, width: int = MAP_WIDTH, row_px: int | None = None) -> np.ndarray:
    """Nearest-neighbour enlarge an (rows, cols, 3) map so cells are visible."""
    rows, cols = rgb.shape[:2]
    col_rep = max(1, int(np.ceil(width / cols)))
    row_rep = row_px or max(4, int(np.ceil(160 / rows)))
    return np.repeat(np.repeat(rgb, row_rep, axis=0), col_rep, axis=1)


def stiffness_map(result: Any) -> np.ndarray:
    """log10 c as an image: one row per rod (rod 1 on top), phase left to right.

    Stiffness spans decades along the cilium; a log colour scale shows the wave in
    every rod, not just in the stiffest.
    """
    c = np.asarray(result.c, float).T  # (N, L)
    return _upscale(colormap(np.log10(np.where(c > 0, c, np.nan))))


def residual_map(result: Any) -> np.ndarray:
    """Force residual q_model − q_rel as an image, rods × phase, zero white."""
    r = np.asarray(result.residual, float).T  # (N, G)
    return _upscale(diverging(r))


def map_caption(result: Any, what: str, values: np.ndarray) -> str:
    """Markdown caption with the colour range, since images carry no axes."""
    finite = np.asarray(values, float)[np.isfinite(values)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 0.0)
    n = result.c.shape[1]
    return (
        f"<small>{what}: rows = rods 1 (top) … {n} (bottom); columns = phase 0 → 1. Range {lo:.3g} … {hi:.3g}.</small>"
    )
