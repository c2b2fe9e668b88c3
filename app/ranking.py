"""The Effects tab: rank candidate effects in the background, with progress and cancel.

:func:`run_ranking` is the one place the app calls ``cilia_core.diagnose``. The
:class:`RankingPanel` runs it on its own worker (a slider move never discards a
ranking, and the rest of the tab stays usable), shows a progress bar with what it is
doing and the time left (both reported by the core), can be cancelled (the core's
worker processes are stopped), and forgets or marks stale every ranking that no longer
belongs to the trace and settings on screen. The ranking chooses its own control law,
so the fit's law and L are not part of what it depends on.
"""

from __future__ import annotations

import dataclasses
import html
import threading
import time
import traceback
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import viser

from cilia_core.diagnose import (
    CONTROL_CHOICES,
    ControlChoice,
    ErrorHistory,
    check_c_harmonics,
    diagnose,
)
from cilia_core.errors import CiliaCancelled, CiliaInputError, CiliaSolverError
from cilia_core.trajectory import (
    CHORD_RUNS,
    FUNCTIONALS,
    MAX_REFINE,
    REFINE_METHODS,
    REFINE_RUNS,
    check_functional,
    check_refine,
    check_refine_method,
)

from . import figures, problems_view
from .fitting import FitParams, FitService, LatestOnlyWorker, trace_key

if TYPE_CHECKING:
    from cilia_core.trace import Trace

Progress = Callable[[float, str], None]


class RankingCancelled(Exception):
    """The user cancelled the ranking."""


def ranking_key(trace: Trace, params: FitParams) -> tuple[Any, ...]:
    """What a ranking depends on: the trace and every setting diagnose takes.

    Not the fit's control law or L: the diagnosis chooses its own law from a ladder by
    its information criterion, so changing them leaves the ranking as it is.
    """
    return (trace_key(trace), params.n_rods, params.damping, params.stiffness_max,
            params.smoothing, frozenset(params.effects))


def run_ranking(
    trace: Trace,
    settings: FitParams,
    *,
    progress: Progress,
    cancel: threading.Event,
    history: ErrorHistory | None = None,
    add: Any = None,
    calibrate: bool = False,
    detect: bool = False,
    refine: int = 0,
    refine_method: str = "lm",
    ladder: ControlChoice = "auto",
    functional: str = "weak",
    c_harmonics: int = 0,
) -> Any:
    """Rank the effects for ``trace`` under ``settings`` (or add ``add`` to a diagnosis).

    ``progress(fraction, text)`` is called by the core as its work ends; setting
    ``cancel`` stops it (its worker processes are terminated) and raises
    :class:`RankingCancelled`. ``refine`` (training runs of the output-error refinement,
    0 = off), ``refine_method``, ``ladder`` (the law families the base is chosen from),
    ``functional`` and ``c_harmonics`` are ``diagnose``'s ``refine``, ``refine_method``,
    ``control``, ``functional`` and ``law_c_harmonics``; an added effect keeps the
    diagnosis's own.
    """
    if cancel.is_set():
        raise RankingCancelled
    try:
        if add is not None:
            diagnosis, name = add
            progress(0.0, f"adding {name} (law {diagnosis.control['label']} kept) and re-ranking the rest…")
            result = diagnosis.add(name, progress=progress, cancel=cancel)
        else:
            how = (f", each control refined by output error ({refine_method}, {refine} runs)"
                   if refine else "")
            among = "" if ladder == "auto" else f" ({ladder} laws only)"
            if c_harmonics:
                among += f", smooth M=4 with c(t) varying by {c_harmonics} harmonics among them"
            if functional != "weak":
                among += f", {functional} functional"
            progress(0.0, f"choosing the control law{among} and scoring each candidate on "
                          f"{trace.n_frames} frames{how}…")
            result = diagnose(
                trace,
                n_rods=settings.n_rods,
                damping=settings.damping,
                stiffness_max=settings.stiffness_max,
                smoothing=settings.smoothing,
                effects=settings.effects,
                history=history,
                calibrate=calibrate,
                detect=calibrate and detect,
                refine=refine,
                refine_method=refine_method,
                control=ladder,
                functional=functional,
                law_c_harmonics=c_harmonics,
                progress=progress,
                cancel=cancel,
            )
    except CiliaCancelled:
        raise RankingCancelled from None
    if cancel.is_set():
        raise RankingCancelled
    return result


def what_it_could_show(diagnosis: Any) -> str:
    """What this diagnosis could and could not have found in this trace, in words."""
    effects = [s for s in diagnosis.ranking if s.kind == "effect"]
    words = [html.escape(s.detectability) for s in effects if s.detectability]
    nothing = not any(s.significant for s in effects)
    if words:
        head = ("**Nothing is significant. What this diagnosis could and could not have found in "
                "this trace:**" if nothing else "**What this diagnosis can find in this trace:**")
        return "\n".join([head, ""] + [f"- {w}" for w in words])
    if nothing:
        return ("**Nothing is significant.** That may mean the effects are absent, or that this "
                "diagnosis could not find them in this trace: tick *Calibrate* and *Detectability* and rank "
                "again to learn how large each effect would have to be for it to be found.")
    return ""


class _Job:
    """One ranking run: its cancel flag and its progress, read by the ticker."""

    def __init__(self, key: tuple[Any, ...], what: str) -> None:
        self.key = key
        self.cancel = threading.Event()
        self.started = time.monotonic()
        self.fraction = 0.0
        self.text = what

    def report(self, fraction: float, text: str) -> None:
        self.fraction, self.text = float(fraction), text


class RankingPanel:
    """GUI and state of the ranking of one tab (built inside the Effects tab)."""

    _last_seconds: float | None = None  # the last ranking's duration, shared: it seeds the estimate

    def __init__(
        self,
        client: viser.ClientHandle,
        service: FitService,
        *,
        current: Callable[[], tuple[Trace, FitParams]],
        notify: Callable[..., None],
        on_add: Callable[[str], None],
        font: Callable[[], int],
    ) -> None:
        self.client = client
        self.service = service
        self._current = current
        self._notify = notify
        self._on_add = on_add
        self._font = font
        self._lock = threading.RLock()
        self.diagnosis: Any = None
        self.diag_key: tuple[Any, ...] | None = None
        self.stale = False
        self._history: ErrorHistory | None = None
        self._history_key: tuple[Any, ...] | None = None
        self._job: _Job | None = None
        self.worker: LatestOnlyWorker[Any] = LatestOnlyWorker(name=f"cilia-rank-{client.client_id}")
        self.add_buttons: dict[str, viser.GuiButtonHandle] = {}
        self.diag_plot: viser.GuiPlotlyHandle | None = None
        gui = client.gui
        self.calibrate_box = gui.add_checkbox(
            "Calibrate", initial_value=False,
            hint="p-values from null beats simulated without each screened effect (minutes); "
                 "off: the screen alone decides, and the table says the verdicts are uncalibrated")
        self.detect_box = gui.add_checkbox(
            "Detectability", initial_value=False,
            hint="with Calibrate: the size of each effect this diagnosis would find in this trace with "
                 "80% power, by simulation (minutes more); says what a 'not significant' could and "
                 "could not have found")
        self.ladder_dd = gui.add_dropdown(
            "Law ladder", options=CONTROL_CHOICES, initial_value="auto",
            hint="the laws the ranking chooses its base law from: auto scores the smooth (M = 1…4) "
                 "and the free (L = 5, 10, 20) ladders; smooth or free scores that family only, "
                 "faster (the command line's --control)")
        self.functional_dd = gui.add_dropdown(
            "Functional", options=FUNCTIONALS, initial_value="weak",
            hint="what every control is identified with: weak (tested against smooth windows; the "
                 "free law's switches stay out of the fit), strong (pointwise), or per-family (the "
                 "smooth laws pointwise, the free laws weak: in the benchmark it found damping on "
                 "smooth- and varying-law beats that weak misses, and lost some under the paper's "
                 "law) (the command line's --functional)")
        self.charm_box = gui.add_number(
            "c(t) harmonics (0 = off)", initial_value=0, min=0, max=8, step=1,
            hint="adds smooth M = 4 with each rod's stiffness varying by this many harmonics to the "
                 "ladder (auto or smooth): for beats whose stiffness changes through the cycle; "
                 "it earns its place with the strong or per-family functional (the command "
                 "line's --c-harmonics)")
        self.refine_box = gui.add_number(
            "Refine runs (0 = off)", initial_value=0, min=0, max=MAX_REFINE, step=1,
            hint="refine every control by output error on the training beats' raw angles, at most "
                 f"this many forward runs each ({REFINE_RUNS} is the command line's --refine): the "
                 "inverse method's control is biased on noisy beats, and refining it gives the test "
                 "more power; several times slower")
        self.refine_dd = gui.add_dropdown(
            "Refine method", options=REFINE_METHODS, initial_value="lm",
            hint="lm: Levenberg–Marquardt until converged; chord: a few steps at a fixed damping "
                 f"({CHORD_RUNS} runs are enough), several times faster, with the smooth *Law "
                 "ladder* only (the command line's --refine-method)")
        self.rank_button = gui.add_button("Rank effects", icon=viser.Icon.LIST_NUMBERS)
        self.cancel_button = gui.add_button("Cancel ranking", icon=viser.Icon.X, color="red", visible=False)
        self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
        self.progress_md = gui.add_markdown("", visible=False)
        self.ranking_md = gui.add_markdown(
            "Press *Rank effects* to see which missing physics explains most of the "
            "model's failure (held-out trajectory error; the control law is chosen too)."
        )
        self.add_folder = gui.add_folder("Add an effect")
        self.diag_folder = gui.add_folder("Error as effects are added")
        with self.diag_folder:
            self.diag_md = gui.add_markdown("", order=100)
        gui.add_markdown(
            "<small>The ranking chooses its own control law: a ladder (smooth with M = 1…4 "
            "harmonics, free with L = 5, 10, 20 intervals on three grid phases, or one family of "
            "them under *Law ladder*) is scored and the "
            "law with the lowest information criterion is the base; richer laws stay in the table "
            "as candidate explanations (no Add button: choose them in *Model*). The held-out error "
            "is a trajectory error: the forward motion of the model identified on the other beats "
            "against the measured angles of the held-out beat, not a force residual. Mean K and the "
            "residual in the status line are those of the fit with the law chosen in *Model*, "
            "which is why changing that law or L does not make the ranking stale.</small>"
        )
        self.rank_button.on_click(lambda _: self.rank())
        self.cancel_button.on_click(lambda _: self.cancel())
        self._ticker = threading.Thread(target=self._tick, name=f"cilia-rank-tick-{client.client_id}", daemon=True)
        self._closed = threading.Event()
        self._ticker.start()

    # -------------------------------------------------------------- actions
    def rank(self) -> None:
        """Rank the effects for the trace and settings now on screen."""
        trace, params = self._current()
        key = ranking_key(trace, params)
        base = key[:-1]
        with self._lock:
            if self._history_key != base:  # a new trace or new settings start a new history
                self._history, self._history_key = ErrorHistory(), base
            history = self._history
        calibrate, detect = bool(self.calibrate_box.value), bool(self.detect_box.value)
        ladder = self.ladder_dd.value
        if ladder not in CONTROL_CHOICES:  # a crafted client can send any string
            self._notify("Could not rank effects", f"unknown control laws {ladder!r}; choose "
                         + ", ".join(CONTROL_CHOICES), color="red")
            return
        runs, harm = self.refine_box.value, self.charm_box.value
        try:  # the core's own checks, before a worker starts (viser may send 2.0 for 2)
            functional = check_functional(self.functional_dd.value)  # a crafted client again
            refine = check_refine(int(runs) if float(runs).is_integer() else runs)
            method = check_refine_method(self.refine_dd.value, control=ladder, refine=refine)
            c_harmonics = check_c_harmonics(int(harm) if float(harm).is_integer() else harm,
                                            control=ladder)
        except CiliaInputError as exc:
            self._notify("Could not rank effects", str(exc), color="red")
            return
        self._start(key, "ranking", lambda job: run_ranking(trace, params, progress=job.report,
                                                          cancel=job.cancel, history=history,
                                                          calibrate=calibrate, detect=detect,
                                                          refine=refine, refine_method=method,
                                                          ladder=ladder, functional=functional,
                                                          c_harmonics=c_harmonics))

    def add(self, name: str) -> None:
        """Add an effect: the fit takes it too, and the rest is re-ranked."""
        with self._lock:
            diagnosis, stale = self.diagnosis, self.stale
        if diagnosis is None or stale:
            self._notify("Rank effects first", f"{name} can be added after a ranking of this trace and settings.")
            return
        button = self.add_buttons.pop(name, None)
        if button is not None:
            button.remove()
        trace, params = self._current()
        key = ranking_key(trace, dataclasses.replace(params, effects=(*params.effects, name)))
        self._on_add(name)
        self._start(key, f"adding {name}", lambda job: run_ranking(trace, params, progress=job.report,
                                                                  cancel=job.cancel, add=(diagnosis, name)))

    def cancel(self) -> None:
        """Cancel the running ranking: its result is dropped and the button is back at once."""
        with self._lock:
            job, self._job = self._job, None
        if job is not None:
            job.cancel.set()
        self._show_idle("Ranking cancelled." if job is not None else "")

    def _start(self, key: tuple[Any, ...], what: str, run: Callable[[_Job], Any]) -> None:
        job = _Job(key, what)
        with self._lock:
            old, self._job = self._job, job
        if old is not None:
            old.cancel.set()
        with self.client.atomic():
            self.rank_button.disabled = True
            self.rank_button.label = "Ranking effects…"
            self.cancel_button.visible = True
            self.progress.value, self.progress.visible = 0.0, True
            self.progress_md.visible = True
            self.progress_md.content = f"<small>{what}: starting…</small>"

        def work() -> Any:
            if job.cancel.is_set():
                raise RankingCancelled
            result = self.service.run(lambda: run(job))
            return job, result

        self.worker.submit(work, self._done, self._failed)

    # ------------------------------------------------------------- results
    def _done(self, out: tuple[_Job, Any]) -> None:
        job, diagnosis = out
        with self._lock:
            if job.cancel.is_set() or self._job is not job or self._closed.is_set():
                return  # cancelled or replaced: dropped
            self._job = None
            RankingPanel._last_seconds = time.monotonic() - job.started
            self.diagnosis, self.diag_key = diagnosis, job.key
        trace, params = self._current()
        self.stale = ranking_key(trace, params) != job.key
        with self.client.atomic():
            self._show_idle("")
            self._draw(diagnosis)

    def _failed(self, exc: BaseException) -> None:
        if isinstance(exc, RankingCancelled) or self._closed.is_set():
            return
        with self._lock:
            self._job = None
        self._show_idle("")
        if isinstance(exc, CiliaInputError):
            self._notify("Could not rank effects", str(exc), color="red")
        elif isinstance(exc, CiliaSolverError):
            self._notify("Ranking failed: a solver did not succeed", str(exc), color="red")
        else:
            traceback.print_exception(exc)
            self._notify("Ranking failed (internal error)", f"{type(exc).__name__}: {exc}")

    def _show_idle(self, text: str) -> None:
        with self.client.atomic():
            self.rank_button.disabled = False
            self.rank_button.label = "Rank effects"
            self.cancel_button.visible = False
            self.progress.visible = False
            self.progress_md.content = f"<small>{text}</small>" if text else ""
            self.progress_md.visible = bool(text)

    def follow(self, trace: Trace, params: FitParams) -> None:
        """Called for every new fit: forget a ranking of another trace, mark one of other settings stale."""
        with self._lock:
            diagnosis, key = self.diagnosis, self.diag_key
        if diagnosis is None or key is None:
            return
        if key[0] != trace_key(trace):
            with self._lock:
                self.diagnosis = self.diag_key = None
                self._history = self._history_key = None
                self.stale = False
            with self.client.atomic():
                self._clear_buttons()
                self.ranking_md.content = (
                    f"A new trace (**{trace.source or 'trace'}**) is loaded: the previous ranking was "
                    "for another trace and has been cleared. Press *Rank effects* to rank for this one."
                )
                self.diag_md.content = ""
                if self.diag_plot is not None:
                    self.diag_plot.remove()
                    self.diag_plot = None
            return
        stale = ranking_key(trace, params) != key
        if stale != self.stale:
            self.stale = stale
            with self.client.atomic():
                self._draw(diagnosis)

    # ---------------------------------------------------------------- drawing
    def _clear_buttons(self) -> None:
        for button in self.add_buttons.values():
            button.remove()
        self.add_buttons.clear()

    def _draw(self, diagnosis: Any) -> None:
        rows = []
        if self.stale:
            rows += ["**⚠ Stale:** the settings changed since this ranking (it used "
                     f"{_describe(diagnosis.params)}). Press *Rank effects* again; the Add buttons are off.", ""]
        control = diagnosis.control
        best = diagnosis.best
        rows += [
            f"**Control law:** {control['label']} ({html.escape(str(control['reason']))})"
            + _functional_text(diagnosis),
            "",
            f"**Model:** {diagnosis.model_label}{_included_text(diagnosis)} · held-out error "
            f"**{diagnosis.base_error:.4g}** ({diagnosis.base_error_deg:.3g}°) · {diagnosis.n_params} parameters · "
            + (f"best explanation: **{best.effect}**" if best is not None
               else "no single best explanation (nothing significant, or the top is confounded)"),
            "",
            problems_view.diagnosis_problems(diagnosis),
            "",
            f"**Verdicts:** {html.escape(diagnosis.calibration_text().removeprefix('verdicts: '))}",
            "",
            _refined_text(diagnosis.params.get("refine", 0), diagnosis.params.get("refine_method", "lm")),
            "",
            "| candidate | kind | law | before | after | gain | ΔIC | p (Holm) | significant "
            "| found (80%) above | confounded with | coefficients (±) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for score in diagnosis.ranking:
            pv = "–" if score.p_value is None else f"{score.p_value:.2g} ({score.p_adjusted:.2g})"
            det = ", ".join(f"{k} {v:.3g}" for k, v in (score.detectable_above or {}).items()) or "–"
            rows.append(
                f"| {score.effect} | {score.kind} | {score.law} | {score.error_before:.4g} | "
                f"{score.error_after:.4g} | {score.gain:+.1%} | {score.delta_ic:+.1f} | {pv} | "
                f"{'**yes**' if score.significant else why_not_significant(score)} | {det} | "
                f"{', '.join(score.confounded_with) or '–'} | "
                f"{html.escape(score.coefficient_text()) or '–'} |"
            )
        why = [f"- **{sc.effect}:** {html.escape(sc.verdict)}" for sc in diagnosis.ranking
               if sc.kind == "effect" and sc.verdict]
        if why:
            rows += ["", "**Why (not) significant:**", "", *why]
        if said := diagnosis.uncertainty_text():
            rows += ["", f"<small>{html.escape(said)}</small>"]
        rows += ["", what_it_could_show(diagnosis)]
        notes = [html.escape(sc.coefficient_note) for sc in diagnosis.ranking if sc.coefficient_note]
        if notes:
            rows += ["", "**Coefficients:**", ""] + [f"- {n}" for n in notes]
        flags = diagnosis.flags_by_kind()
        if flags:
            rows += ["", "Implausible parameters: " + ", ".join(f"{k} × {v}" for k, v in flags.items())]
        rows += ["", f"<small>{html.escape(diagnosis.error_metric)}</small>"]
        self.ranking_md.content = "\n".join(rows)
        self._clear_buttons()
        with self.add_folder:
            for k, score in enumerate(diagnosis.ranking):
                if score.kind != "effect":  # a richer control law: chosen in Model, not added
                    continue
                name = str(score.effect)
                button = self.client.gui.add_button(
                    f"Add {name}",
                    icon=viser.Icon.PLUS,
                    color="green" if score.significant else None,
                    hint=f"held-out error {score.error_before:.3g} → {score.error_after:.3g} with law {score.law}",
                    disabled=self.stale,
                    order=k,
                )
                button.on_click(lambda _, n=name: self.add(n))
                self.add_buttons[name] = button
        entries = list(diagnosis.history.entries)
        fig = figures.history_plot([e.model for e in entries], [e.error for e in entries],
                                   title="Held-out error as effects are added", y_title="held-out error",
                                   log=False, font=self._font())
        if self.diag_plot is None:
            with self.diag_folder:
                self.diag_plot = self.client.gui.add_plotly(fig, aspect=0.6, order=1)
        else:
            self.diag_plot.figure = fig
        lines = ["| # | model | error | parameters |", "|---|---|---|---|"]
        for i, e in enumerate(entries, start=1):
            lines.append(f"| {i} | {e.model} | {e.error:.4g} | {e.n_params} |")
        self.diag_md.content = "\n".join(lines)

    def _tick(self) -> None:
        """Twice a second: move the bar and say what runs and how long is left."""
        while not self._closed.wait(0.5):
            with self._lock:
                job = self._job
            if job is None:
                continue
            elapsed = time.monotonic() - job.started
            expected = RankingPanel._last_seconds
            if 0.02 < job.fraction < 1.0:
                left = elapsed * (1.0 - job.fraction) / job.fraction
                value, eta = 100.0 * job.fraction, f"about {left:.0f} s left"
            elif expected:
                left = max(0.0, expected - elapsed)
                value = min(95.0, 100.0 * elapsed / expected)
                eta = f"about {left:.0f} s left (the last ranking took {expected:.0f} s)" if left > 0 else "nearly done"
            else:
                value, eta = min(90.0, 3.0 * elapsed), "time left known after the first ranking"
            try:
                with self.client.atomic():
                    self.progress.value = value
                    self.progress_md.content = f"<small>{job.text} · {elapsed:.0f} s · {eta}</small>"
            except Exception:
                if self._closed.is_set():
                    return
                traceback.print_exc()

    def close(self) -> None:
        self._closed.set()
        with self._lock:
            if self._job is not None:
                self._job.cancel.set()
        self.worker.close()


def why_not_significant(score: Any) -> str:
    """The significant column of an effect that is not: why, when the stepwise test says."""
    note = score.step_note()
    return f"no ({note})" if note else "no"


def _included_text(diagnosis: Any) -> str:
    """The coefficients of the effects already in the model, as fitted in this ranking."""
    parts = [f"{name} " + ", ".join(f"{k}={v:.4g}" for k, v in coefs.items())
             for name, coefs in diagnosis.coefficients.items() if coefs]
    return f" ({html.escape('; '.join(parts))})" if parts else ""


def _refined_text(refine: int, method: str = "lm") -> str:
    if refine:
        return (f"**Controls:** refined by output error on the training beats' raw angles ({method}, "
                f"at most {refine} runs each)")
    return "**Controls:** the inverse method's, not refined (set *Refine runs* for more power on noisy beats)"


def _functional_text(diagnosis: Any) -> str:
    """What the laws were identified with, when it is not the default weak form."""
    asked = diagnosis.params.get("functional", "weak")
    if asked == "weak":
        return ""
    used = diagnosis.control.get("functional", asked)
    if asked == "per-family":
        return (f" · identified {'pointwise' if used == 'strong' else 'in the weak form'} (per-family "
                "functional: smooth laws pointwise, free laws weak)")
    return " · identified pointwise (strong functional)"


def _describe(params: dict[str, Any]) -> str:
    return ", ".join(f"{k}={params[k]:g}" if isinstance(params.get(k), float) else f"{k}={params.get(k)}"
                     for k in ("n_rods", "damping") if k in params)
