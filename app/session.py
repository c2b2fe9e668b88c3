"""One browser tab: its own trace, settings, fit, GUI and scene.

Each tab gets a :class:`Session` built from ``client.gui`` and ``client.scene``, so one
student's upload or slider never reaches another student's screen. Fits run on the
session's :class:`~app.fitting.LatestOnlyWorker`, never in a GUI callback, so the UI
stays live and the last good result stays drawn until the newest one replaces it.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import threading
import time
import traceback
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import viser

from cilia_core.diagnose import ErrorHistory, diagnose
from cilia_core.effects import EFFECTS
from cilia_core.errors import CiliaInputError
from cilia_core.formats import load_trace
from cilia_core.pipeline import fit

from . import export, plots, problems_view, validate
from .fitting import FitParams, LatestOnlyWorker, control_laws
from .help import CONTROLS, figure_svg, long_help
from .loader import hide_paths, load_upload
from .scene import ChainScene, ColourBy, colormap

if TYPE_CHECKING:
    from cilia_core.trace import Trace

    from .server import CiliaApp

DownloadKind = Literal["json", "csv", "html", "fourier"]
MAX_UPLOAD_BYTES = 20 * 1024 * 1024
FRAME_SECONDS = 1.0 / 25.0


def load_trace_file(path: Path, *, fps: float | None = None, pixel_size: float | None = None,
                    time_unit: str | None = None) -> Trace:
    """Read a trace in any format ``cilia_core.formats`` knows."""
    return load_trace(path, fps=fps, pixel_size=pixel_size, time_unit=time_unit)  # type: ignore[arg-type]


def effect_registry() -> dict[str, Any]:
    """The core's candidate effects, by name."""
    return dict(EFFECTS)


def available_effects() -> dict[str, Any]:
    """Effects ``fit`` can include (all registered ones, once it takes ``effects``)."""
    return effect_registry() if "effects" in inspect.signature(fit).parameters else {}


@dataclasses.dataclass
class HistoryEntry:
    label: str
    error: float
    residual: float


class Session:
    """GUI, scene and state of one connected client."""

    def __init__(self, client: viser.ClientHandle, app: CiliaApp) -> None:
        self.client = client
        self.app = app
        self.trace: Trace = app.trace
        self._candidate: Trace | None = None
        self.params: FitParams = app.default_params
        self.result: Any = None
        self.history: list[HistoryEntry] = []
        self.notifications: list[tuple[str, str]] = []  # (title, body), for tests and logs
        self.downloads: list[tuple[str, bytes]] = []
        self.phase = 0.0
        self._lock = threading.RLock()
        self._quiet = threading.local()
        self._closed = threading.Event()
        self._play = threading.Event()
        self._effects = available_effects()
        self.worker: LatestOnlyWorker[Any] = LatestOnlyWorker(
            name=f"cilia-fit-{client.client_id}", on_busy=self._on_busy
        )
        # Diagnosis has its own worker: a slider move must not discard a running ranking.
        self.diag_worker: LatestOnlyWorker[Any] = LatestOnlyWorker(
            name=f"cilia-diagnose-{client.client_id}", on_busy=self._on_diag_busy
        )
        self.diagnosis: Any = None
        self.diag_effects: tuple[str, ...] = ()
        self.diag_history: Any = None
        self.diag_trace: Trace | None = None
        with client.atomic():
            self.scene = ChainScene(client.scene)
            self._build_gui()
        self._player = threading.Thread(target=self._playback_loop, name=f"cilia-play-{client.client_id}", daemon=True)
        self._player.start()
        self.request_fit(label="start")

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.client.gui
        gui.configure_theme(control_width="large", show_share_button=False)
        self.status = gui.add_markdown("**Cilia Beat Lab** · fitting the sample beat…")
        self.progress = gui.add_progress_bar(100.0, animated=True, visible=False)
        tabs = gui.add_tab_group()

        with tabs.add_tab("Beat", icon=viser.Icon.PLAYER_PLAY):
            self.play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY, hint=CONTROLS["playback"])
            self.phase_slider = gui.add_slider(
                "Phase", min=0.0, max=1.0, step=0.001, initial_value=0.0, hint="Phase of the beat"
            )
            self.speed = gui.add_slider("Speed (beats/s)", min=0.05, max=3.0, step=0.05, initial_value=0.5)
            self.show_measured = gui.add_checkbox("Show measured (blue)", True)
            self.show_simulated = gui.add_checkbox("Show simulated (orange)", True)
            self.colour_by = gui.add_dropdown(
                "Colour rods",
                ("chain colour", "K_i (whole beat)", "force residual (now)"),
                initial_value="chain colour",
                hint=CONTROLS["colour"],
            )
            self.legend = gui.add_markdown("<small>Blue: measured beat (smoothed). Orange: forward simulation.</small>")

        with tabs.add_tab("Model", icon=viser.Icon.ADJUSTMENTS):
            n0 = self.params.n_rods or self.trace.n_rods
            self.n_rods = gui.add_slider("N rods", min=2, max=max(40, n0), step=1, initial_value=n0, hint=CONTROLS["N"])
            self.n_intervals = gui.add_slider(
                "L intervals",
                min=2,
                max=250,
                step=1,
                initial_value=self.params.n_intervals,
                hint=CONTROLS["L"],
            )
            self.damping = gui.add_number("b damping", initial_value=self.params.damping, min=0.0, hint=CONTROLS["b"])
            c0 = self.params.stiffness_max
            self.stiffness_max = gui.add_number(
                "C bound (0 = none)",
                initial_value=0.0 if math.isinf(c0) else c0,
                min=0.0,
                hint=CONTROLS["C"],
            )
            self.smoothing_auto = gui.add_checkbox(
                "Smoothing auto (GCV)", self.params.smoothing is None, hint=CONTROLS["smoothing"]
            )
            self.smoothing_log = gui.add_slider(
                "log10 λ",
                min=-12.0,
                max=2.0,
                step=0.25,
                initial_value=-6.0,
                disabled=self.params.smoothing is None,
                hint=CONTROLS["smoothing"],
            )
            self.control = gui.add_dropdown(
                "Control law",
                control_laws(),
                initial_value=self.params.control,
                hint=CONTROLS["control"],
            )
            self.effect_boxes: dict[str, viser.GuiCheckboxHandle] = {}
            if self._effects:
                with gui.add_folder("Effects on/off"):
                    for name, effect in self._effects.items():
                        self.effect_boxes[name] = gui.add_checkbox(
                            name,
                            name in self.params.effects,
                            hint=_first_line(getattr(effect, "explanation", "")),
                        )
            self.refit_button = gui.add_button("Refit now", icon=viser.Icon.REFRESH)
            gui.add_markdown("\n\n".join(CONTROLS[k] for k in ("N", "L", "b", "C")))

        with tabs.add_tab("Plots", icon=viser.Icon.CHART_LINE):
            self.plot_rod = gui.add_slider("Rod for φ(t)", min=1, max=n0, step=1, initial_value=1)
            self.phi_plot = None
            self.k_plot = None
            self.c_rods = gui.add_text("Rods for c(t)", _default_rods(n0))
            self.c_lines = None
            self.c_map = None
            self.c_caption = None
            self.res_map = None
            self.res_caption = None
            self._plots_folder = gui.add_folder("Figures")

        with tabs.add_tab("Effects", icon=viser.Icon.FLASK):
            self.rank_button = gui.add_button("Rank effects", icon=viser.Icon.LIST_NUMBERS)
            self.ranking_md = gui.add_markdown(
                "Press *Rank effects* to see which missing physics explains most of the "
                "model's failure (held-out force error, smooth control law)."
            )
            self._ranking_folder = gui.add_folder("Add an effect")
            self.add_effect_buttons: dict[str, viser.GuiButtonHandle] = {}
            self.diag_plot = None
            self._diag_folder = gui.add_folder("Error as effects are added")
            with self._diag_folder:
                self.diag_md = gui.add_markdown("", order=100)
            self.history_plot = None
            self._history_folder = gui.add_folder("Fit error after each change")
            with self._history_folder:
                self.history_md = gui.add_markdown("", order=100)
            explained = effect_registry()
            if explained:
                with gui.add_folder("What each effect is", expand_by_default=False):
                    for name, effect in explained.items():
                        gui.add_markdown(f"**{name}** — " + (getattr(effect, "explanation", "") or ""))

        with tabs.add_tab("Data", icon=viser.Icon.FILE):
            self.trace_md = gui.add_markdown(self._trace_summary(self.trace))
            self.fps = gui.add_number(
                "fps (0 = file)",
                initial_value=0.0,
                min=0.0,
                hint="Frame rate for files that number frames instead of timing them.",
            )
            self.time_unit = gui.add_dropdown(
                "time column", problems_view.TIME_UNITS, initial_value="auto",
                hint="What the file's time column holds (frames are divided by fps); "
                "auto: whole numbers are frames, anything else seconds.",
            )
            self.pixel_size = gui.add_number(
                "µm per pixel (0 = file)",
                initial_value=0.0,
                min=0.0,
                hint="Pixel size for traces in image pixels; lengths are then shown in µm.",
            )
            self.upload = gui.add_upload_button("Upload trace", icon=viser.Icon.UPLOAD, hint=CONTROLS["upload"])
            self.download_json = gui.add_button("Download fit (JSON)", icon=viser.Icon.DOWNLOAD)
            self.download_csv = gui.add_button("Download fit (CSV)", icon=viser.Icon.DOWNLOAD)
            self.export_html = gui.add_button(
                "Export animation (HTML)", icon=viser.Icon.MOVIE, hint=CONTROLS["download"]
            )
            self.download_fourier = gui.add_button(
                "Download beat shape (Fourier)", icon=viser.Icon.DOWNLOAD,
                hint="Cos/sin coefficient tables of the smoothed beat (Poon et al. layout), zipped.",
            )
            self.problems_md = gui.add_markdown("")
            gui.add_markdown(problems_view.UNITS_NOTE)

        with tabs.add_tab("Help", icon=viser.Icon.HELP):
            gui.add_markdown("\n\n".join(CONTROLS.values()))
            text = long_help()
            if text:
                with gui.add_folder("More", expand_by_default=False):
                    svg = figure_svg()
                    if svg:
                        gui.add_html(f'<div style="width:100%">{svg}</div>')
                    gui.add_markdown(text)

        self._wire_callbacks()

    def _wire_callbacks(self) -> None:
        self.play.on_click(lambda _: self.toggle_play())
        self.phase_slider.on_update(lambda _: self._on_phase())
        for handle in (self.show_measured, self.show_simulated, self.colour_by):
            handle.on_update(lambda _: self._on_view_change())
        for handle in (
            self.n_rods,
            self.n_intervals,
            self.damping,
            self.stiffness_max,
            self.smoothing_log,
            self.control,
            *self.effect_boxes.values(),
        ):
            handle.on_update(lambda _: self._on_setting())
        self.smoothing_auto.on_update(lambda _: self._on_smoothing_auto())
        self.refit_button.on_click(lambda _: self.request_fit(label="refit", force=True))
        self.plot_rod.on_update(lambda _: self._draw_plots(phi_only=True))
        self.c_rods.on_update(lambda _: self._draw_plots())
        self.upload.on_upload(lambda _: self.on_upload(self.upload.value.name, self.upload.value.content))
        self.download_json.on_click(lambda _: self.send_download("json"))
        self.download_csv.on_click(lambda _: self.send_download("csv"))
        self.export_html.on_click(lambda _: self.send_download("html"))
        self.download_fourier.on_click(lambda _: self.send_download("fourier"))
        self.rank_button.on_click(lambda _: self.rank_effects())

    # ------------------------------------------------------------ settings
    def settings_from_gui(self) -> FitParams:
        """Read the controls into the settings of the next fit."""
        # Checked on the server: a crafted message can send NaN, 1e308 or N = 1.
        return validate.fit_settings(
            n_rods=self.n_rods.value,
            n_intervals=self.n_intervals.value,
            damping=self.damping.value,
            stiffness_max=self.stiffness_max.value,
            smoothing_auto=self.smoothing_auto.value,
            smoothing_log=self.smoothing_log.value,
            control=self.control.value,
            effects={name: box.value for name, box in self.effect_boxes.items()},
        )

    def _quietly(self) -> bool:
        return getattr(self._quiet, "on", False)

    def _set_quietly(self, handle: Any, value: Any) -> None:
        """Change a control without firing its refit callback."""
        self._quiet.on = True
        try:
            handle.value = value
        finally:
            self._quiet.on = False

    def _on_setting(self) -> None:
        if not self._quietly():
            self.request_fit()

    def _on_smoothing_auto(self) -> None:
        auto = bool(self.smoothing_auto.value)
        self.smoothing_log.disabled = auto
        lam = getattr(getattr(self.result, "smooth", None), "lam", None)
        if not auto and lam is not None and np.all(np.asarray(lam) > 0):
            # Start the manual slider at what GCV chose, so unticking changes nothing yet.
            value = float(np.clip(np.round(np.log10(np.median(lam)) * 4) / 4, -12.0, 2.0))
            self._set_quietly(self.smoothing_log, value)
        self._on_setting()

    # ------------------------------------------------------------- fitting
    def request_fit(self, *, label: str | None = None, force: bool = False) -> int:
        """Queue a fit of the current (or just uploaded) trace with the GUI settings."""
        try:
            params = self.settings_from_gui() if hasattr(self, "n_rods") else self.params
        except CiliaInputError as exc:  # refused, with a notification; the last fit stays
            self.notify("Could not refit: setting refused", str(exc), color="red")
            return 0
        with self._lock:
            trace = self._candidate or self.trace
            before = self.params if self.result is not None else None
        if not force and trace is self.trace and self.result is not None and params == self.params:
            return 0
        text = label or params.describe_change(before)
        return self.worker.submit(
            lambda: self.app.service.fit(trace, params),
            lambda result: self._on_fit_done(trace, params, result, text),
            lambda exc: self._on_fit_error(trace, exc),
        )

    def _on_diag_busy(self, busy: bool) -> None:
        if self._closed.is_set():
            return
        self.rank_button.disabled = busy
        self.rank_button.label = "Ranking effects…" if busy else "Rank effects"
        self.progress.visible = busy or self.worker.busy

    def _on_busy(self, busy: bool) -> None:
        if self._closed.is_set():
            return
        self.progress.visible = busy
        if busy and self.result is not None:
            self.status.content = self._status_text(refitting=True)

    def _on_fit_done(self, trace: Trace, params: FitParams, result: Any, label: str) -> None:
        if self._closed.is_set():
            return
        new_trace = False
        with self._lock:
            if self._candidate is trace:
                self.trace, self._candidate, new_trace = trace, None, True
            self.params = params
            self.result = result
            self.history.append(
                HistoryEntry(
                    label=f"{trace_name(trace)}: {label}" if new_trace else label,
                    error=float(result.K_mean),
                    residual=float(result.residual_rms_rel),
                )
            )
        with self.client.atomic():
            if new_trace:
                self.trace_md.content = self._trace_summary(trace)
            n = int(result.phi_smooth.shape[1])
            self.plot_rod.max = n
            if self.plot_rod.value > n:
                self._set_quietly(self.plot_rod, n)
            self.status.content = self._status_text()
            self.problems_md.content = problems_view.problems_markdown(result)
            self._draw_plots()
            self._draw_history()
            self.draw_scene()

    def _on_fit_error(self, trace: Trace, exc: BaseException) -> None:
        with self._lock:
            rejected_upload = self._candidate is trace
            if rejected_upload:
                self._candidate = None
        if isinstance(exc, CiliaInputError):
            title = "Could not fit this trace" if rejected_upload else "Could not refit"
            body = str(exc)
        else:
            traceback.print_exception(exc)
            title, body = "Fit failed (internal error)", f"{type(exc).__name__}: {exc}"
        if rejected_upload:
            body += " — the previous trace and fit are kept."
            self._set_quietly(self.n_rods, self.params.n_rods or self.trace.n_rods)
        self.notify(title, body, color="red")
        if self.result is not None:
            self.status.content = self._status_text()

    def notify(self, title: str, body: str, *, color: str | None = None) -> None:
        title, body = hide_paths(title), hide_paths(body)  # never show the server's paths
        self.notifications.append((title, body))
        self.client.add_notification(
            title,
            body,
            auto_close_seconds=12.0,
            color=color,  # type: ignore[arg-type]
        )

    # -------------------------------------------------------------- upload
    def on_upload(self, name: str, content: bytes) -> bool:
        """Read an uploaded trace; on success refit with it, otherwise keep everything."""
        safe = Path(name or "upload").name or "upload"
        if len(content) > MAX_UPLOAD_BYTES:
            self.notify("File too large", f"{safe}: {len(content)} bytes (limit 20 MB)", color="red")
            return False
        if not content:
            self.notify("Empty file", f"{safe} is empty; nothing was changed.", color="red")
            return False
        try:
            fps, px = validate.upload_options(self.fps.value, self.pixel_size.value)
            # In a worker process killed after a time limit; messages name only `safe`.
            trace = load_upload(safe, content, fps=fps, pixel_size=px,
                                time_unit=problems_view.time_unit_option(str(self.time_unit.value)))
        except CiliaInputError as exc:
            self.notify(f"Could not read {safe}", f"{exc} — the current trace and fit are kept.", color="red")
            return False
        except Exception as exc:  # the core should raise CiliaInputError; be safe anyway
            traceback.print_exc()
            self.notify(f"Could not read {safe}", f"internal error ({type(exc).__name__})", color="red")
            return False
        if trace.warnings:
            self.notify(
                f"{safe}: read with warnings",
                "; ".join(trace.warnings[:3])
                + (f" (and {len(trace.warnings) - 3} more: all are in the Data tab)"
                   if len(trace.warnings) > 3 else ""),
                color="yellow",
            )
        with self._lock:
            self._candidate = trace
        self.n_rods.max = max(self.n_rods.max, trace.n_rods)
        self._set_quietly(self.n_rods, trace.n_rods)
        self.request_fit(label="upload", force=True)
        return True

    # ------------------------------------------------------------ downloads
    def send_download(self, kind: DownloadKind) -> None:
        """Send the current fit (or the animation) to this browser only."""
        result = self.result
        if result is None:
            self.notify("Nothing to download yet", "The fit is still running.")
            return
        stem = Path(trace_name(self.trace)).stem or "cilia"
        if kind == "json":
            payload = json.dumps(result.to_json(), indent=1).encode()
            filename = f"{stem}_fit.json"
        elif kind == "csv":
            payload = export.fit_csv(result)
            filename = f"{stem}_fit.csv"
        elif kind == "fourier":
            payload = problems_view.fourier_zip(result, stem)
            filename = f"{stem}_fourier.zip"
        else:
            payload = self.export_animation().encode()
            filename = f"{stem}_beat.html"
        self.downloads.append((filename, payload))
        self.client.send_file_download(filename, payload, save_immediately=True)

    def export_animation(self) -> str:
        """Record one beat of this tab's scene into a standalone HTML page."""
        result = self.result
        with self._lock:
            return export.record_beat_html(self, result)

    # ------------------------------------------------------------- effects
    def rank_effects(self) -> None:
        """Rank the candidate effects for the current trace and settings (issue 4)."""
        params = self.settings_from_gui()
        trace = self.trace
        with self._lock:
            effects = self.diag_effects
            if self.diag_trace is not trace:  # a new trace starts a new history
                self.diag_history = ErrorHistory()
                self.diag_trace = trace
            history = self.diag_history

        def job() -> Any:
            # The angle simulation per effect would cost ~5× more; the ranking uses forces.
            return self.app.service.run(
                lambda: diagnose(
                    trace,
                    n_rods=params.n_rods,
                    damping=params.damping,
                    n_intervals=params.n_intervals,
                    stiffness_max=params.stiffness_max,
                    smoothing=params.smoothing,
                    effects=effects,
                    simulate_angles=False,
                    history=history,
                )
            )

        self.diag_worker.submit(job, self._on_ranking, self._on_diag_error)

    def add_effect(self, name: str) -> None:
        """Add an effect to the model: re-rank the rest and record the error it reaches."""
        with self._lock:
            diagnosis = self.diagnosis
        if diagnosis is None:
            self.notify("Rank effects first", f"{name} can be added after a ranking.")
            return
        button = self.add_effect_buttons.pop(name, None)
        if button is not None:
            button.remove()
        box = self.effect_boxes.get(name)
        if box is not None and not box.value:
            box.value = True  # the fit takes the effect too (fires a refit)
        self.diag_worker.submit(
            lambda: self.app.service.run(lambda: diagnosis.add(name)),
            self._on_ranking,
            self._on_diag_error,
        )

    def _on_diag_error(self, exc: BaseException) -> None:
        if isinstance(exc, CiliaInputError):
            self.notify("Could not rank effects", str(exc), color="red")
        else:
            traceback.print_exception(exc)
            self.notify("Ranking failed (internal error)", f"{type(exc).__name__}: {exc}")

    def _on_ranking(self, diagnosis: Any) -> None:
        if self._closed.is_set():
            return
        with self._lock:
            self.diagnosis = diagnosis
            self.diag_effects = tuple(diagnosis.effects)
        rows = [
            f"**Model:** {diagnosis.model_label} · held-out error "
            f"**{diagnosis.base_error:.4g}** · {diagnosis.n_params} parameters",
            "",
            "| effect | before | after | gain | significant |",
            "|---|---|---|---|---|",
        ]
        for score in diagnosis.ranking:
            rows.append(
                f"| {score.effect} | {score.error_before:.4g} | {score.error_after:.4g} | "
                f"{score.gain:+.1%} | {'**yes**' if score.significant else 'no'} |"
            )
        flags = diagnosis.flags_by_kind()
        if flags:
            rows += ["", "Implausible parameters: " + ", ".join(f"{k} × {v}" for k, v in flags.items())]
        rows += ["", f"<small>{diagnosis.error_metric}</small>"]
        with self.client.atomic():
            self.ranking_md.content = "\n".join(rows)
            for button in self.add_effect_buttons.values():
                button.remove()
            self.add_effect_buttons.clear()
            with self._ranking_folder:
                for k, score in enumerate(diagnosis.ranking):
                    name = str(score.effect)
                    button = self.client.gui.add_button(
                        f"Add {name}",
                        icon=viser.Icon.PLUS,
                        color="green" if score.significant else None,
                        hint=f"held-out error {score.error_before:.3g} → {score.error_after:.3g}",
                        order=k,
                    )
                    button.on_click(lambda _, n=name: self.add_effect(n))
                    self.add_effect_buttons[name] = button
            self._draw_diag_history(diagnosis.history)

    def _draw_diag_history(self, history: Any) -> None:
        entries = list(history.entries)
        spec = plots.error_history(
            [e.error for e in entries], title="Held-out error as effects are added", label="error", log=False
        )
        if self.diag_plot is None:
            with self._diag_folder:
                self.diag_plot = self.client.gui.add_uplot(**spec, aspect=1.6, order=1)
        else:
            _update_uplot(self.diag_plot, spec)
        lines = ["| # | model | error | parameters |", "|---|---|---|---|"]
        for i, e in enumerate(entries, start=1):
            lines.append(f"| {i} | {e.model} | {e.error:.4g} | {e.n_params} |")
        self.diag_md.content = "\n".join(lines)

    # ------------------------------------------------------------- drawing
    def _draw_plots(self, *, phi_only: bool = False) -> None:
        result = self.result
        if result is None:
            return
        gui = self.client.gui
        with self._lock, self.client.atomic(), self._plots_folder:
            phi = plots.phi_plot(result, validate.rod(self.plot_rod.value, result.phi_smooth.shape[1]))
            if self.phi_plot is None:
                self.phi_plot = gui.add_uplot(**phi, aspect=1.6, order=1)
            else:
                _update_uplot(self.phi_plot, phi)
            if phi_only:
                return
            lines = plots.stiffness_lines(result, _parse_rods(self.c_rods.value))
            if self.c_lines is None:
                self.c_map = gui.add_image(plots.stiffness_map(result), label="c_i(t)", order=2, format="png")
                self.c_caption = gui.add_markdown("", order=3)
                self.c_lines = gui.add_uplot(**lines, aspect=1.6, order=4)
                self.res_map = gui.add_image(plots.residual_map(result), label="force residual", order=5, format="png")
                self.res_caption = gui.add_markdown("", order=6)
                self.k_plot = gui.add_uplot(**plots.k_per_rod(result), aspect=1.6, order=7)
            else:
                assert self.c_map and self.res_map and self.k_plot
                self.c_map.image = plots.stiffness_map(result)
                _update_uplot(self.c_lines, lines)
                self.res_map.image = plots.residual_map(result)
                _update_uplot(self.k_plot, plots.k_per_rod(result))
            assert self.c_caption and self.res_caption
            self.c_caption.content = plots.map_caption(result, "stiffness c (log colour scale)", result.c)
            self.res_caption.content = plots.map_caption(result, "force residual", result.residual)

    def _draw_history(self) -> None:
        spec = plots.error_history([h.error for h in self.history])
        if self.history_plot is None:
            with self._history_folder:
                self.history_plot = self.client.gui.add_uplot(**spec, aspect=1.6, order=1)
        else:
            _update_uplot(self.history_plot, spec)
        lines = ["| # | change | mean K | rel. residual |", "|---|---|---|---|"]
        for i, h in enumerate(self.history[-12:], start=max(1, len(self.history) - 11)):
            lines.append(f"| {i} | {h.label} | {h.error:.3g} | {h.residual:.3g} |")
        self.history_md.content = "\n".join(lines)

    def draw_scene(self, *, phase: float | None = None) -> None:
        """Draw the chains at ``phase`` (default: the current one) with the current result."""
        result = self.result
        if result is None:
            return
        with self._lock:
            p = self.phase if phase is None else validate.phase(phase)
            g = int(p * result.phi_smooth.shape[0]) % result.phi_smooth.shape[0]
            colours = None
            mode: ColourBy = self.colour_by.value  # type: ignore[assignment]
            if mode == "K_i (whole beat)":
                colours = colormap(np.log10(np.maximum(result.K, 1e-300)))
            elif mode == "force residual (now)":
                colours = colormap(np.abs(result.residual[g]), lo=0.0)
            with self.client.atomic():
                self.scene.measured.set_visible(bool(self.show_measured.value))
                self.scene.simulated.set_visible(bool(self.show_simulated.value))
                self.scene.draw(result.phi_smooth[g], result.phi_sim[g], sim_colours=colours)

    def _on_phase(self) -> None:
        if self._quietly():
            return
        try:
            self.phase = validate.phase(self.phase_slider.value)
        except CiliaInputError as exc:
            self.notify("Setting refused", str(exc), color="red")
            return
        self.draw_scene()

    def _on_view_change(self) -> None:
        mode = self.colour_by.value
        ramp = " Rod colour: dark blue = low → green → yellow → red = high"
        self.legend.content = (
            "<small>Blue: measured beat (smoothed). Orange: forward simulation."
            + ("" if mode == "chain colour" else f"{ramp} {mode}.")
            + "</small>"
        )
        self.draw_scene()

    def toggle_play(self) -> None:
        if self._play.is_set():
            self._play.clear()
            self.play.label, self.play.icon = "Play", viser.Icon.PLAYER_PLAY
        else:
            self._play.set()
            self.play.label, self.play.icon = "Pause", viser.Icon.PLAYER_PAUSE

    @property
    def playing(self) -> bool:
        return self._play.is_set()

    def _playback_loop(self) -> None:
        last = time.perf_counter()
        while not self._closed.is_set():
            if not self._play.wait(timeout=0.5) or self._closed.is_set():
                last = time.perf_counter()
                continue
            now = time.perf_counter()
            try:
                speed = validate.speed(self.speed.value)
            except CiliaInputError:
                speed = 0.5
            self.phase = (self.phase + (now - last) * speed) % 1.0
            last = now
            try:
                self.draw_scene()
                self._set_quietly(self.phase_slider, round(self.phase, 3))
            except Exception:
                if self._closed.is_set():
                    return
                traceback.print_exc()
            time.sleep(FRAME_SECONDS)

    def close(self) -> None:
        """Stop this tab's threads (the client is gone)."""
        self._closed.set()
        self._play.set()
        self.worker.close()
        self.diag_worker.close()

    # ------------------------------------------------------------- text
    def _status_text(self, *, refitting: bool = False) -> str:
        r = self.result
        if r is None:
            return "**Cilia Beat Lab** · fitting…"
        p = self.params
        timings = dict(getattr(r, "timings", {}))
        seconds = float(timings.get("total", sum(timings.values())))
        state = " · **refitting…**" if refitting else ""
        return (
            f"**{trace_name(self.trace)}** · N={r.phi_smooth.shape[1]} L={r.c.shape[0]} "
            f"b={p.damping:g} · mean K = {float(r.K_mean):.3g} · "
            f"rel. residual {float(r.residual_rms_rel):.3g} · fit {seconds:.2f} s{state}"
            + problems_view.status_suffix(r)
        )

    @staticmethod
    def _trace_summary(trace: Trace) -> str:
        period = f"{trace.period * 1e3:.1f} ms" if trace.period else "estimated"
        warn = "".join(f"\n- ⚠ {w}" for w in trace.warnings)  # all of them, none hidden
        meta = trace.meta
        units = [f"format {meta['format']}" if meta.get("format") else "",
                 f"units {meta['units']}" if meta.get("units") else "",
                 f"pixel size {meta['pixel_size_um']:g} µm" if meta.get("pixel_size_um") else "pixel size: none",
                 f"{meta['fps']:g} fps" if meta.get("fps") else "fps: times from the file",
                 f"cilium {meta['length_um']:.3g} µm" if meta.get("length_um") else ""]
        units_line = " · ".join(u for u in units if u)
        return (f"**Trace** `{trace_name(trace)}`: {trace.n_frames} frames, {trace.n_rods} rods, "
                f"period {period}.\n\n<small>{units_line}</small>{warn}")


def trace_name(trace: Trace) -> str:
    return Path(trace.source).name if trace.source else "trace"


def _first_line(text: str) -> str:
    return text.strip().splitlines()[0] if text.strip() else ""


def _default_rods(n: int) -> str:
    picks = sorted({1, max(1, n // 4), max(1, n // 2), n})
    return ", ".join(str(p) for p in picks)


def _parse_rods(text: str) -> list[int]:
    out = []
    for part in text.replace(";", ",").split(","):
        part = part.strip()
        if part.isdigit():
            out.append(int(part))
    return out[:6]


def _update_uplot(handle: Any, spec: dict[str, Any]) -> None:
    """Replace a chart's data, series and title (call inside ``client.atomic()``)."""
    handle.data = tuple(np.asarray(a, np.float64) for a in spec["data"])
    handle.series = spec["series"]
    handle.title = spec["title"]
