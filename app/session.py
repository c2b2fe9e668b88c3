"""One browser tab: its own trace, settings, fit, GUI and scene.

Each tab gets a :class:`Session` built from ``client.gui`` and ``client.scene``, so one
student's upload or slider never reaches another student's screen. The parts live in
their own modules: :mod:`app.layout` (which control sits where), :mod:`app.controller`
(settings → fits), :mod:`app.ranking` (the Effects tab), :mod:`app.playback`,
:mod:`app.teach` and :mod:`app.figures`. Fits run on a worker, never in a GUI callback,
so the UI stays live and the last good result stays drawn until the newest replaces it.
"""

from __future__ import annotations

import json
import threading
import traceback
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import viser

from cilia_core.effects import EFFECTS
from cilia_core.errors import CiliaInputError

from . import export, figures, layout, problems_view, validate
from .controller import Controller
from .files import Files
from .fitting import FitParams, FitService, LatestOnlyWorker
from .loader import hide_paths
from .loading import TraceFile
from .playback import Player
from .ranking import RankingPanel
from .scene import ChainScene, colormap, colour_key_html
from .teach import SAMPLE_DIR, Teacher

if TYPE_CHECKING:
    from cilia_core.trace import Trace

DownloadKind = Literal["json", "csv", "html", "fourier"]


class Session:
    """GUI, scene and state of one connected client."""

    def __init__(
        self,
        client: viser.ClientHandle,
        *,
        trace: Trace,
        params: FitParams,
        service: FitService,
        source: TraceFile | None = None,
    ) -> None:
        self.client = client
        self.notifications: list[tuple[str, str]] = []  # (title, body), for tests and logs
        self.downloads: list[tuple[str, bytes]] = []
        self.font = 13
        self._quiet = threading.local()
        self._closed = threading.Event()
        self._draw_lock = threading.RLock()
        self.figs: dict[str, viser.GuiPlotlyHandle] = {}
        with client.atomic():
            self.scene = ChainScene(client.scene)
            self.gui = g = layout.build(client.gui, params, trace.n_rods, dict(EFFECTS))
            self.fit = Controller(g, service, trace, params, name=str(client.client_id),
                                  set_quietly=self._set_quietly, notify=self.notify, on_result=self._on_result,
                                  on_busy=self._on_busy, closed=self._closed)
            with g.effects_tab:
                self.ranking = RankingPanel(client, service, current=lambda: (self.fit.trace, self.fit.params),
                                            notify=self.notify, on_add=self._tick_effect, font=lambda: self.font)
                with client.gui.add_folder("What each effect is", expand_by_default=False):
                    for name, effect in EFFECTS.items():
                        client.gui.add_markdown(f"**{name}** — " + (getattr(effect, "explanation", "") or ""))
            self.files = Files(g, self.fit, source, notify=self.notify, set_quietly=self._set_quietly,
                               quietly=self._quietly)
            with g.teach_tab:
                self.teacher = Teacher(self)
            self.files.show_trace(trace)
            self._wire()
        self.plots_worker: LatestOnlyWorker[None] = LatestOnlyWorker(name=f"cilia-plots-{client.client_id}")
        self.player = Player(speed=self._speed, on_frame=self._on_play_frame,
                             name=f"cilia-play-{client.client_id}")
        self.fit.request(label="start")

    # ---------------------------------------------------------- shortcuts
    @property
    def trace(self) -> Trace:
        return self.fit.trace

    @property
    def result(self) -> Any:
        return self.fit.result

    @property
    def params(self) -> FitParams:
        return self.fit.params

    @property
    def worker(self) -> LatestOnlyWorker[Any]:
        return self.fit.worker

    @property
    def history(self) -> list[Any]:
        return self.fit.history

    @property
    def phase(self) -> float:
        return self.player.phase

    def _wire(self) -> None:
        g = self.gui
        g.play.on_click(lambda _: self.toggle_play())
        g.phase_slider.on_update(lambda _: self._on_phase(g.phase_slider))
        g.plot_phase.on_update(lambda _: self._on_phase(g.plot_phase))
        for handle in (g.show_measured, g.show_simulated, g.colour_by):
            handle.on_update(lambda _: self._on_view_change())
        for handle in (g.n_rods, g.n_intervals, g.damping, g.stiffness_max, g.smoothing_log, g.control,
                       g.n_harmonics, *g.effect_boxes.values()):
            handle.on_update(lambda _: self._on_setting())
        g.smoothing_auto.on_update(lambda _: self._on_smoothing_auto())
        g.refit_button.on_click(lambda _: self.fit.request(label="refit", force=True))
        g.plot_rod.on_update(lambda _: self._quietly() or self.redraw_figures(only=("phi",)))
        g.c_rods.on_update(lambda _: self._quietly() or self.redraw_figures(only=("c_lines",)))
        g.upload.on_upload(lambda _: self.on_upload(g.upload.value.name, g.upload.value.content))
        g.fps.on_update(lambda _: self.files.reread())
        g.pixel_size.on_update(lambda _: self.files.reread())
        g.time_unit.on_update(lambda _: self.files.reread())
        g.download_json.on_click(lambda _: self.send_download("json"))
        g.download_csv.on_click(lambda _: self.send_download("csv"))
        g.export_html.on_click(lambda _: self.send_download("html"))
        g.download_fourier.on_click(lambda _: self.send_download("fourier"))
        g.fullscreen.on_click(lambda _: self.full_screen())

    def _quietly(self) -> bool:
        return getattr(self._quiet, "on", False)

    def _set_quietly(self, handle: Any, value: Any) -> None:
        """Change a control without firing its callback."""
        self._quiet.on = True
        try:
            handle.value = value
        finally:
            self._quiet.on = False

    # ------------------------------------------------------------ settings
    def _on_setting(self) -> None:
        if not self._quietly():
            self.fit.sync_law_controls()
            self.fit.request()

    def _on_smoothing_auto(self) -> None:
        if self._quietly():
            return
        g = self.gui
        auto = bool(g.smoothing_auto.value)
        g.smoothing_log.disabled = auto
        lam = getattr(getattr(self.result, "smooth", None), "lam", None)
        if not auto and lam is not None and np.all(np.asarray(lam) > 0):
            # Start the manual slider at what GCV chose, so unticking changes nothing yet.
            value = float(np.clip(np.round(np.log10(np.median(lam)) * 4) / 4, -12.0, 2.0))
            self._set_quietly(g.smoothing_log, value)
        self.fit.request()

    def _tick_effect(self, name: str) -> None:
        box = self.gui.effect_boxes.get(name)
        if box is not None and not box.value:
            box.value = True  # the fit takes the effect too (fires a refit)

    def set_controls(self, **values: Any) -> None:
        """Set Model controls by name (``control="smooth"``) and refit once."""
        for key, value in values.items():
            self._set_quietly(getattr(self.gui, key), value)
        self.fit.sync_law_controls()
        self.fit.request()

    def set_view(self, *, colour: str, speed: float, play: bool) -> None:
        self.gui.speed.value = speed
        self.gui.colour_by.value = colour
        if play != self.player.playing:
            self.toggle_play()

    def full_screen(self) -> None:
        """Fold both panels away so the 3D view fills the page."""
        self.gui.figures_panel.minimize()
        self.client.gui.main_panel.minimize()

    def _on_busy(self, busy: bool) -> None:
        if self._closed.is_set():
            return
        self.gui.progress.visible = busy
        if busy and self.result is not None:
            self.gui.status.content = self.status_text(refitting=True)

    def notify(self, title: str, body: str, *, color: str | None = None) -> None:
        title, body = hide_paths(title), hide_paths(body)  # never show the server's paths
        self.notifications.append((title, body))
        self.client.add_notification(title, body, auto_close_seconds=12.0, color=color)  # type: ignore[arg-type]

    # --------------------------------------------------------------- files
    def on_upload(self, name: str, content: bytes) -> bool:
        """Read an uploaded trace; on success refit with it, otherwise keep everything."""
        return self.files.load(TraceFile.upload(name, content), uploaded=True)

    def load_file(self, path: Path) -> bool:
        """Load a file of the server's own (the teacher's presets)."""
        return self.files.load(TraceFile.local(path), uploaded=False)

    def ensure_sample(self) -> None:
        if self.trace.source != "ciliary_beat.csv":
            self.load_file(SAMPLE_DIR / "ciliary_beat.csv")

    # ------------------------------------------------------------ results
    def _on_result(self, trace: Trace, params: FitParams, result: Any, new_trace: bool) -> None:
        g = self.gui
        with self.client.atomic():
            if new_trace:
                self.files.adopt()
                self.files.show_trace(trace)
                self._set_quietly(g.c_rods, layout.default_rods(result.n_rods))
            n = result.n_rods
            g.plot_rod.max = n
            if g.plot_rod.value > n:
                self._set_quietly(g.plot_rod, n)
            g.status.content = self.status_text()
            g.problems_md.content = problems_view.problems_markdown(result)
            self.ranking.follow(trace, params)
            self.redraw_figures()
            self.draw_scene()

    def status_text(self, *, refitting: bool = False) -> str:
        """The status line; each part is one entry, so more can be added."""
        r, p = self.result, self.params
        if r is None:
            return "**Cilia Beat Lab** · fitting…"
        timings = dict(getattr(r, "timings", {}))
        seconds = float(timings.get("total", sum(timings.values())))
        c = "∞" if not np.isfinite(p.stiffness_max) else f"{p.stiffness_max:g}"
        law = f"law {p.control}" + (f" M={p.n_harmonics}" if p.control == "smooth" else "")
        head = [f"**{self.trace.source or 'trace'}**", f"N={r.n_rods} L={r.n_intervals} b={p.damping:g} C={c}",
                law, f"effects: {', '.join(p.effects) or 'none'}",
                f"mean K = {float(r.K_mean):.3g}", f"rel. residual {float(r.residual_rms_rel):.3g}",
                f"fit {seconds:.2f} s" + (" · **refitting…**" if refitting else "")
                + problems_view.status_suffix(r)]
        conf = r.params.get("period_confidence")
        method = r.params.get("period_method") or "?"
        confidence = f", confidence {conf:.2f}" if conf is not None else ""
        period = f"{problems_view.period_text(r)} ({method}{confidence})"
        units = {"um": "µm"}.get(self.trace.meta.get("units"), self.trace.meta.get("units"))
        tail = [period, "angles in rad, time as phase of the beat", f"lengths in {units}" if units else ""]
        return " · ".join(head) + "\n\n<small>" + " · ".join(t for t in tail if t) + "</small>"

    # ------------------------------------------------------------- figures
    def redraw_figures(self, *, only: tuple[str, ...] | None = None) -> None:
        """Rebuild the figures (all, or the named ones) from the current result."""
        result = self.result
        if result is None:
            return
        g, f, ph = self.gui, self.font, self.phase
        rods, dropped = layout.parse_rods(str(g.c_rods.value), result.n_rods)
        g.c_rods_md.content = (f"<small>Not on this {result.n_rods}-rod chain (skipped): {', '.join(dropped)}</small>"
                               if dropped else "")
        g.c_rods_md.visible = bool(dropped)
        makers = {
            "c_map": (g.maps_tab, lambda: figures.stiffness_map(result, phase=ph, font=f)),
            "psi0_map": (g.maps_tab, lambda: figures.psi0_map(result, phase=ph, font=f)),
            "res_map": (g.maps_tab, lambda: figures.residual_map(result, phase=ph, font=f)),
            "err_map": (g.maps_tab, lambda: figures.angle_error_map(result, phase=ph, font=f)),
            "phi": (g.lines_tab, lambda: figures.phi_lines(result, validate.rod(g.plot_rod.value, result.n_rods),
                                                           phase=ph, font=f)),
            "c_lines": (g.lines_tab, lambda: figures.stiffness_lines(result, rods or [1], phase=ph, font=f)),
            "k": (g.lines_tab, lambda: figures.k_per_rod(result, font=f)),
            "history": (g.history_tab, self._history_figure),
        }
        with self._draw_lock, self.client.atomic():
            for order, (key, (tab, make)) in enumerate(makers.items()):
                if only is not None and key not in only:
                    continue
                fig = make()
                if key in self.figs:
                    self.figs[key].figure = fig
                else:
                    with tab:
                        self.figs[key] = self.client.gui.add_plotly(fig, aspect=0.62, order=10 + order)
            if only is None or "history" in only:
                self._history_table()

    def _history_figure(self) -> Any:
        h = self.fit.history
        n = self.result.n_rods
        return figures.history_plot([e.label for e in h], [e.error for e in h], log=True, font=self.font,
                                    title=f"Mean K after each change ({self.trace.source or 'trace'}, N={n})",
                                    y_title="mean K")

    def _history_table(self) -> None:
        h = self.fit.history
        others = len(self.fit.histories) - 1
        lines = [f"<small>This trace at N={self.result.n_rods} only; "
                 f"{others} other trace/N series kept apart.</small>" if others > 0 else "", "",
                 "| # | change | mean K | rel. residual |", "|---|---|---|---|"]
        for i, e in enumerate(h[-12:], start=max(1, len(h) - 11)):
            lines.append(f"| {i} | {e.label} | {e.error:.3g} | {e.residual:.3g} |")
        self.gui.history_md.content = "\n".join(lines)

    # --------------------------------------------------------------- scene
    def draw_scene(self, *, phase: float | None = None) -> None:
        """Draw the chains at ``phase`` (default: the current one) with the current result."""
        result = self.result
        if result is None:
            return
        g = self.gui
        with self._draw_lock:
            p = self.phase if phase is None else validate.phase(phase)
            grid = result.phi_smooth.shape[0]
            k = int(p * grid) % grid
            colours, key = None, ""
            mode = g.colour_by.value
            if mode == "K_i (whole beat)":
                logk = np.log10(np.maximum(result.K, 1e-300))
                colours = colormap(logk)
                key = colour_key_html(float(np.nanmin(logk)), float(np.nanmax(logk)), "log10 K_i, simulated rods")
            elif mode == "force residual (now)":
                res = np.abs(result.residual[k])
                colours = colormap(res, lo=0.0)
                key = colour_key_html(0.0, float(np.nanmax(res)), "|force residual| now (model units)")
            with self.client.atomic():
                g.colour_key.content, g.colour_key.visible = key, bool(key)
                self.scene.measured.set_visible(bool(g.show_measured.value))
                self.scene.simulated.set_visible(bool(g.show_simulated.value))
                self.scene.draw(result.phi_smooth[k], result.phi_sim[k], sim_colours=colours)

    def _on_phase(self, slider: Any) -> None:
        """A phase chosen in the Beat tab or the figures panel moves the 3D view and every cursor."""
        if self._quietly():
            return
        try:
            self.player.phase = validate.phase(slider.value)
        except CiliaInputError as exc:
            self.notify("Setting refused", str(exc), color="red")
            return
        other = self.gui.plot_phase if slider is self.gui.phase_slider else self.gui.phase_slider
        self._set_quietly(other, round(self.player.phase, 3))
        self.draw_scene()
        cursors = ("c_map", "psi0_map", "res_map", "err_map", "phi", "c_lines")
        self.plots_worker.submit(lambda: self.redraw_figures(only=cursors), lambda _: None, traceback.print_exception)

    def _speed(self) -> float:
        try:
            return validate.speed(self.gui.speed.value)
        except CiliaInputError:  # a crafted value: play at the default speed
            return 0.5

    def _on_play_frame(self, phase: float) -> None:
        self.draw_scene()
        self._set_quietly(self.gui.phase_slider, round(phase, 3))
        self._set_quietly(self.gui.plot_phase, round(phase, 3))

    def _on_view_change(self) -> None:
        self.gui.legend.content = "<small>Blue: measured beat (smoothed). Orange: forward simulation." + (
            "" if self.gui.colour_by.value == "chain colour" else " The measured chain turns faint while the "
            "simulated one is coloured; the scale is above.") + "</small>"
        self.draw_scene()

    def toggle_play(self) -> None:
        playing = self.player.toggle()
        g = self.gui
        g.play.label, g.play.icon = ("Pause", viser.Icon.PLAYER_PAUSE) if playing else ("Play", viser.Icon.PLAYER_PLAY)
        if not playing:  # the cursors in the figures follow when playback stops
            self.plots_worker.submit(lambda: self.redraw_figures(), lambda _: None, traceback.print_exception)

    @property
    def playing(self) -> bool:
        return self.player.playing

    # ------------------------------------------------------------ downloads
    def send_download(self, kind: DownloadKind) -> None:
        """Send the current fit (or the animation) to this browser only."""
        result = self.result
        if result is None:
            self.notify("Nothing to download yet", "The fit is still running.")
            return
        stem = Path(self.trace.source or "cilia").stem or "cilia"
        if kind == "json":
            payload, filename = json.dumps(result.to_json(), indent=1).encode(), f"{stem}_fit.json"
        elif kind == "csv":
            payload, filename = export.fit_csv(result), f"{stem}_fit.csv"
        elif kind == "fourier":
            payload, filename = problems_view.fourier_zip(result, stem), f"{stem}_fourier.zip"
        else:
            payload, filename = self.export_animation().encode(), f"{stem}_beat.html"
        self.downloads.append((filename, payload))
        self.client.send_file_download(filename, payload, save_immediately=True)

    def export_animation(self) -> str:
        """Record one beat of this tab's scene into a standalone HTML page."""
        seconds = 1.0 / self._speed()
        with self._draw_lock:
            html = export.record_beat_html(self.client, self.scene, lambda p: self.draw_scene(phase=p), seconds)
            self.draw_scene()
        return html

    def close(self) -> None:
        """Stop this tab's threads (the client is gone)."""
        self._closed.set()
        self.player.close()
        self.fit.worker.close()
        self.plots_worker.close()
        self.ranking.close()
