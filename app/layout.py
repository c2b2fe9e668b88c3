"""The GUI of one tab: which control sits where. No behaviour lives here.

The control panel holds the tabs Beat, Model, Effects, Data, Teach and Help; a second,
wide panel docked on the left holds the figures (maps, lines, history), each of which
viser can also enlarge to a modal.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import viser

from . import problems_view
from .fitting import FitParams, control_laws
from .help import CONTROLS, figure_svg, hint, long_help, plain
from .linking import PHASE_LABEL, link_html

FIGURE_PANEL_WIDTH = 640
COLOUR_MODES = ("chain colour", "K_i (whole beat)", "force residual (now)")


@dataclasses.dataclass
class Layout:
    """Handles of every control and container of one tab's GUI."""

    status: viser.GuiMarkdownHandle
    progress: viser.GuiProgressBarHandle
    # Beat
    play: viser.GuiButtonHandle
    phase_slider: viser.GuiSliderHandle
    speed: viser.GuiSliderHandle
    show_measured: viser.GuiCheckboxHandle
    show_simulated: viser.GuiCheckboxHandle
    colour_by: viser.GuiDropdownHandle
    colour_key: viser.GuiHtmlHandle
    legend: viser.GuiMarkdownHandle
    fullscreen: viser.GuiButtonHandle
    # Model
    n_rods: viser.GuiSliderHandle
    n_intervals: viser.GuiSliderHandle
    damping: viser.GuiNumberHandle
    stiffness_max: viser.GuiNumberHandle
    smoothing_auto: viser.GuiCheckboxHandle
    smoothing_log: viser.GuiSliderHandle
    control: viser.GuiDropdownHandle
    n_harmonics: viser.GuiSliderHandle
    effect_boxes: dict[str, viser.GuiCheckboxHandle]
    refit_button: viser.GuiButtonHandle
    # Containers filled by the session's parts
    effects_tab: Any
    teach_tab: Any
    # Data
    trace_md: viser.GuiMarkdownHandle
    warnings_folder: viser.GuiFolderHandle
    warnings_md: viser.GuiMarkdownHandle
    fps: viser.GuiNumberHandle
    time_unit: viser.GuiDropdownHandle
    pixel_size: viser.GuiNumberHandle
    upload: viser.GuiUploadButtonHandle
    upload_md: viser.GuiMarkdownHandle
    download_json: viser.GuiButtonHandle
    download_csv: viser.GuiButtonHandle
    export_html: viser.GuiButtonHandle
    download_fourier: viser.GuiButtonHandle
    problems_md: viser.GuiMarkdownHandle
    # Figures panel
    figures_panel: Any
    maps_tab: Any
    lines_tab: Any
    history_tab: Any
    plot_phase: viser.GuiSliderHandle
    plot_rod: viser.GuiSliderHandle
    c_rods: viser.GuiTextHandle
    c_rods_md: viser.GuiMarkdownHandle
    history_md: viser.GuiMarkdownHandle
    style: viser.GuiHtmlHandle


def build(gui: viser.GuiApi, params: FitParams, n_rods: int, effects: dict[str, Any]) -> Layout:
    """Build every control of one tab, starting from ``params`` on a trace of ``n_rods``."""
    gui.configure_theme(control_width="large", show_share_button=False)
    style = gui.add_html("")
    gui.add_html(link_html())
    status = gui.add_markdown("**Cilia Beat Lab** · fitting the sample beat…")
    progress = gui.add_progress_bar(100.0, animated=True, visible=False)
    tabs = gui.add_tab_group()

    with tabs.add_tab("Beat", icon=viser.Icon.PLAYER_PLAY):
        play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY, hint=hint("playback"))
        phase_slider = gui.add_slider("Phase", min=0.0, max=1.0, step=0.001, initial_value=0.0,
                                      hint="Phase of the beat shown in 3D (also set from the figures panel)")
        speed = gui.add_slider("Speed (beats/s)", min=0.05, max=3.0, step=0.05, initial_value=0.5)
        show_measured = gui.add_checkbox("Show measured (blue)", True)
        show_simulated = gui.add_checkbox("Show simulated (orange)", True)
        colour_by = gui.add_dropdown("Colour rods", COLOUR_MODES, initial_value="chain colour", hint=hint("colour"))
        colour_key = gui.add_html("", visible=False)
        legend = gui.add_markdown("<small>Blue: measured beat (smoothed). Orange: forward simulation.</small>")
        fullscreen = gui.add_button("Full-screen 3D view", icon=viser.Icon.MAXIMIZE,
                                    hint="Fold the panels away; their title bars bring them back.")

    with tabs.add_tab("Model", icon=viser.Icon.ADJUSTMENTS):
        n0 = params.n_rods or n_rods
        n_rods_h = gui.add_slider("N rods", min=2, max=max(40, n0), step=1, initial_value=n0, hint=hint("N"))
        n_intervals = gui.add_slider("L intervals", min=2, max=250, step=1, initial_value=params.n_intervals,
                                     hint=hint("L"))
        damping = gui.add_number("b damping", initial_value=params.damping, min=0.0, hint=hint("b"))
        c0 = params.stiffness_max
        stiffness_max = gui.add_number("C bound (0 = none)", initial_value=0.0 if math.isinf(c0) else c0, min=0.0,
                                       hint=hint("C"))
        smoothing_auto = gui.add_checkbox("Smoothing auto (GCV)", params.smoothing is None, hint=hint("smoothing"))
        smoothing_log = gui.add_slider("log10 λ", min=-12.0, max=2.0, step=0.25, initial_value=-6.0,
                                       disabled=params.smoothing is None, hint=hint("smoothing"))
        control = gui.add_dropdown("Control law", control_laws(), initial_value=params.control, hint=hint("control"))
        n_harmonics = gui.add_slider("M harmonics (smooth)", min=1, max=12, step=1,
                                     initial_value=params.n_harmonics, disabled=params.control != "smooth",
                                     hint=hint("M"))
        effect_boxes: dict[str, viser.GuiCheckboxHandle] = {}
        if effects:
            with gui.add_folder("Effects on/off"):
                for name, effect in effects.items():
                    text = (getattr(effect, "explanation", "") or "").strip().splitlines()
                    effect_boxes[name] = gui.add_checkbox(name, name in params.effects,
                                                          hint=plain(text[0]) if text else None)
        refit_button = gui.add_button("Refit now", icon=viser.Icon.REFRESH)
        gui.add_markdown("\n\n".join(CONTROLS[k] for k in ("N", "L", "b", "C")))

    effects_tab = tabs.add_tab("Effects", icon=viser.Icon.FLASK)
    with effects_tab:
        pass  # filled by the ranking panel

    with tabs.add_tab("Data", icon=viser.Icon.FILE):
        trace_md = gui.add_markdown("")
        warnings_folder = gui.add_folder("Warnings", expand_by_default=False, visible=False)
        with warnings_folder:
            warnings_md = gui.add_markdown("")
        fps = gui.add_number("fps (0 = file)", initial_value=0.0, min=0.0,
                             hint="Frame rate for files that number frames instead of timing them. "
                                  "Changing it re-reads the current file.")
        time_unit = gui.add_dropdown("time column", problems_view.TIME_UNITS, initial_value="auto",
                                     hint="What the file's time column holds (frames are divided by fps); "
                                          "auto: whole numbers are frames, anything else seconds. "
                                          "Changing it re-reads the current file.")
        pixel_size = gui.add_number("µm per pixel (0 = file)", initial_value=0.0, min=0.0,
                                    hint="Pixel size for traces in image pixels; lengths are then shown in µm. "
                                         "Changing it re-reads the current file.")
        upload = gui.add_upload_button("Upload trace", icon=viser.Icon.UPLOAD, hint=hint("upload"))
        upload_md = gui.add_markdown("")
        download_json = gui.add_button("Download fit (JSON)", icon=viser.Icon.DOWNLOAD)
        download_csv = gui.add_button("Download fit (CSV)", icon=viser.Icon.DOWNLOAD)
        export_html = gui.add_button("Export animation (HTML)", icon=viser.Icon.MOVIE, hint=hint("download"))
        download_fourier = gui.add_button(
            "Download beat shape (Fourier)", icon=viser.Icon.DOWNLOAD,
            hint="Cos/sin coefficient tables of the smoothed beat (Poon et al. layout), zipped.")
        problems_md = gui.add_markdown("")
        gui.add_markdown(problems_view.UNITS_NOTE)

    teach_tab = tabs.add_tab("Teach", icon=viser.Icon.SCHOOL)

    with tabs.add_tab("Help", icon=viser.Icon.HELP):
        gui.add_markdown("\n\n".join(CONTROLS.values()))
        text = long_help()
        if text:
            with gui.add_folder("More", expand_by_default=False):
                svg = figure_svg()
                if svg:
                    gui.add_html(f'<div style="width:100%">{svg}</div>')
                gui.add_markdown(text)

    panel = gui.add_panel()
    with panel.add_tab("Maps", viser.Icon.GRID_DOTS) as maps_tab:
        plot_phase = gui.add_slider(PHASE_LABEL, min=0.0, max=1.0, step=0.001, initial_value=0.0,
                                    hint="Moves the 3D chains; the dotted line in every figure marks it. "
                                         "Clicking a figure with a phase axis sets it too.")
    with panel.add_tab("Lines", viser.Icon.CHART_LINE) as lines_tab:
        plot_rod = gui.add_slider("Rod for φ(t)", min=1, max=n0, step=1, initial_value=1)
        c_rods = gui.add_text("Rods for c(t)", default_rods(n0))
        c_rods_md = gui.add_markdown("", visible=False)
    with panel.add_tab("History", viser.Icon.HISTORY) as history_tab:
        history_md = gui.add_markdown("", order=100)
    panel.dock_left()
    panel.set_width(FIGURE_PANEL_WIDTH)

    return Layout(
        status=status, progress=progress, play=play, phase_slider=phase_slider, speed=speed,
        show_measured=show_measured, show_simulated=show_simulated, colour_by=colour_by, colour_key=colour_key,
        legend=legend, fullscreen=fullscreen, n_rods=n_rods_h, n_intervals=n_intervals, damping=damping,
        stiffness_max=stiffness_max, smoothing_auto=smoothing_auto, smoothing_log=smoothing_log, control=control,
        n_harmonics=n_harmonics, effect_boxes=effect_boxes, refit_button=refit_button, effects_tab=effects_tab,
        teach_tab=teach_tab,
        trace_md=trace_md, warnings_folder=warnings_folder, warnings_md=warnings_md, fps=fps,
        time_unit=time_unit, pixel_size=pixel_size, upload=upload, upload_md=upload_md, download_json=download_json,
        download_csv=download_csv, export_html=export_html, download_fourier=download_fourier,
        problems_md=problems_md, figures_panel=panel, maps_tab=maps_tab,
        lines_tab=lines_tab, history_tab=history_tab, plot_phase=plot_phase, plot_rod=plot_rod, c_rods=c_rods,
        c_rods_md=c_rods_md, history_md=history_md, style=style,
    )


def default_rods(n: int) -> str:
    """Base, quarter, middle and tip rods of an N-rod chain."""
    picks = sorted({1, max(1, n // 4), max(1, n // 2), n})
    return ", ".join(str(p) for p in picks)


def parse_rods(text: str, n: int) -> tuple[list[int], list[str]]:
    """Rods named in ``text`` that exist on an N-rod chain (at most 6), and what was dropped."""
    rods: list[int] = []
    dropped: list[str] = []
    for part in text.replace(";", ",").split(","):
        part = part.strip()
        if not part:
            continue
        if part.isdigit() and 1 <= int(part) <= n:
            if int(part) not in rods:
                rods.append(int(part))
        else:
            dropped.append(part)
    return rods[:6], dropped + [str(r) for r in rods[6:]]
