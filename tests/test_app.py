"""Unit tests of the web app: callbacks driven from Python through GUI handle values.

A real viser server runs on 127.0.0.1 (free port) and a plain websocket client plays
the browser, so every session has a real ``ClientHandle``. Fits are real
``cilia_core.pipeline.fit`` calls on the shipped sample beat, kept small (N=10, L=20)
so each takes well under a second.
"""

from __future__ import annotations

import html
import json
import threading
import time
import warnings
from dataclasses import replace
from pathlib import Path

import msgspec  # noqa: E402
import numpy as np
import pytest
import viser  # noqa: E402
import websockets.sync.client  # noqa: E402
from make_traces import write_frames  # noqa: E402
from viser import _messages  # noqa: E402

from app import server as app_server  # noqa: E402
from app.fitting import FitParams, FitService, LatestOnlyWorker  # noqa: E402
from app.loading import load_trace_file  # noqa: E402
from app.server import CiliaApp, is_loopback  # noqa: E402
from app.session import Session  # noqa: E402
from cilia_core.problems import Problem  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data" / "ciliary_beat.csv"
FAST = FitParams(n_rods=10, n_intervals=20)
WAIT = 60.0


class WsClient:
    """A minimal browser stand-in: connects with viser's subprotocol and drains messages."""

    def __init__(self, port: int) -> None:
        self.ws = websockets.sync.client.connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            max_size=None,
        )
        self.received = 0
        # viser counts a client as connected once it reports its camera.
        camera = _messages.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0),
            position=(0.0, -2.0, 0.5),
            fov=1.0,
            near=0.01,
            far=100.0,
            image_height=600,
            image_width=800,
            look_at=(0.0, 0.0, 0.5),
            up_direction=(0.0, 0.0, 1.0),
        )
        self.ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        try:
            while True:
                self.ws.recv()
                self.received += 1
        except Exception:
            return

    def close(self) -> None:
        self.ws.close()
        self._thread.join(5)


def write_angle_table(path: Path, n_rods: int = 8) -> Path:
    """A good upload: the sample beat as an angle table with fewer rods."""
    trace = load_trace_file(SAMPLE)
    from cilia_core.chain import resample_chain

    phi = resample_chain(trace.phi, n_rods)
    cols = ",".join(["time", *[f"phi_{i + 1}" for i in range(n_rods)]])
    rows = [",".join(f"{v:.9g}" for v in (t, *p)) for t, p in zip(trace.time, phi, strict=True)]
    path.write_text(cols + "\n" + "\n".join(rows) + "\n")
    return path


@pytest.fixture(scope="module")
def running_app():
    app = CiliaApp(load_trace_file(SAMPLE), host="127.0.0.1", port=0, params=FAST)
    assert app.wait_ready(WAIT)
    yield app
    app.stop()


@pytest.fixture
def session(running_app):
    client, sess = open_session(running_app)
    yield sess
    client.close()


def open_session(app: CiliaApp) -> tuple[WsClient, Session]:
    before = set(app.sessions)
    client = WsClient(app.port)
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        new = set(app.sessions) - before
        if new:
            sess = app.sessions[new.pop()]
            assert sess.worker.wait_idle(WAIT)
            assert sess.result is not None
            return client, sess
        time.sleep(0.02)
    raise AssertionError("no session was created for the websocket client")


def settle(sess: Session) -> None:
    time.sleep(0.05)
    assert sess.worker.wait_idle(WAIT)


# ---------------------------------------------------------------- pure pieces
def test_loopback_detection():
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5")
    assert not is_loopback("example.org")


def test_serve_warns_when_not_loopback(monkeypatch):
    started = {}

    class Dummy:
        url = "http://x"

        def __init__(self, trace, **kw):
            started.update(kw, trace=trace)

    monkeypatch.setattr(app_server, "CiliaApp", Dummy)
    with pytest.warns(UserWarning, match="anyone who can reach"):
        app_server.serve(SAMPLE, host="0.0.0.0", port=1, block=False, verbose=False)
    assert started["host"] == "0.0.0.0"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        app_server.serve(SAMPLE, port=1, block=False, verbose=False)
    assert started["host"] == "127.0.0.1" and started["port"] == 1
    assert started["params"] == FitParams(n_rods=started["trace"].n_rods, n_intervals=40)  # 40 frames/beat


def test_python_m_app_is_cilia_serve(monkeypatch, capsys):
    """One parser: ``python -m app`` (server._main) parses with ``cilia serve``'s and hands
    the same values to serve; the numerics package does not import the app to offer it."""
    import subprocess
    import sys

    import cilia_core.cli as cli

    got = {}
    monkeypatch.setattr("app.serve", lambda trace, **kw: got.update(kw, trace=trace))  # what cli imports
    monkeypatch.setattr(cli, "_check_port", lambda host, port: None)
    monkeypatch.setattr("cilia_core._kernels.warm_up", lambda: None)
    with pytest.raises(SystemExit) as done:
        app_server._main([str(SAMPLE), "--port", "8123", "-N", "7", "--intervals", "9"])
    assert done.value.code == 0
    assert got == {"trace": str(SAMPLE), "host": "127.0.0.1", "port": 8123, "n_rods": 7, "n_intervals": 9}
    with pytest.raises(SystemExit) as done:
        app_server._main(["--port", "99999"])
    assert done.value.code == 2 and "cilia serve: error: argument --port" in capsys.readouterr().err
    code = "import sys, cilia_core, cilia_core.cli; sys.exit('app' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT).returncode == 0


def test_serve_starts_with_sample_fitted():
    """The default start: shipped sample, loopback, fitted before the first tab opens."""
    app = app_server.serve(port=0, block=False, verbose=False)
    try:
        assert app.server.get_host() == "127.0.0.1"
        assert Path(app.trace.source).name == "ciliary_beat.csv"
        assert app.wait_ready(WAIT)
        client, sess = open_session(app)
        try:
            assert sess.worker.completed == 1 and sess.result.c.shape == (40, app.trace.n_rods)  # L ≤ fpb
            assert sess.result.ok and "ok" in sess.gui.status.content
        finally:
            client.close()
    finally:
        app.stop()


def test_worker_keeps_only_latest_request():
    gate = threading.Event()
    done: list[int] = []
    worker: LatestOnlyWorker[int] = LatestOnlyWorker()

    def job(k: int):
        def run() -> int:
            gate.wait(5)
            return k

        return run

    for k in range(6):
        worker.submit(job(k), done.append, lambda exc: None)
    gate.set()
    assert worker.wait_idle(5)
    assert done == [5], "stale requests must be coalesced or dropped"
    assert worker.dropped >= 4
    worker.close()


def test_fit_service_shares_identical_fits():
    calls = []

    def counting_fit(trace, params):
        calls.append(params)
        time.sleep(0.2)
        return object()

    service = FitService(fit_fn=counting_fit)
    trace = load_trace_file(SAMPLE)
    results = []
    threads = [threading.Thread(target=lambda: results.append(service.fit(trace, FAST))) for _ in range(5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and len({id(r) for r in results}) == 1


def test_params_describe_change():
    a = FitParams(n_rods=10, n_intervals=50)
    b = FitParams(n_rods=10, n_intervals=20, damping=100.0)
    assert b.describe_change(a) == "L 50→20, b 5000→100"
    assert "+drag" in FitParams(effects=("drag",)).describe_change(FitParams())


# --------------------------------------------------------------- session
def test_session_opens_on_fitted_sample(session):
    r = session.result
    assert r.c.shape == (FAST.n_intervals, FAST.n_rods)
    assert np.isfinite(r.K_mean)
    assert "mean K" in session.gui.status.content
    assert {"phi", "k", "c_map", "psi0_map", "res_map", "err_map", "c_lines", "history"} <= set(session.figs)
    assert len(session.history) == 1
    assert "period 40 ms" in session.gui.status.content and "confidence" in session.gui.status.content
    assert session.gui.control.options == ("free",) or "free" in session.gui.control.options


def test_slider_refits_and_plots_change(session):
    old = session.result
    old_c = session.figs["c_lines"].figure.data[0].y
    session.gui.n_intervals.value = 10
    settle(session)
    assert session.result is not old
    assert session.result.c.shape[0] == 10
    assert len(session.figs["c_lines"].figure.data[0].y) != len(old_c)
    assert session.history[-1].label == "L 20→10"
    assert not session.gui.progress.visible


def test_rapid_changes_are_coalesced(session):
    completed = session.worker.completed
    for L in range(11, 19):
        session.gui.n_intervals.value = L
    settle(session)
    assert session.result.c.shape[0] == 18
    assert session.worker.completed - completed < 8
    assert session.params.n_intervals == 18


def test_last_good_result_stays_while_refitting(running_app, monkeypatch):
    client, sess = open_session(running_app)
    try:
        slow_started = threading.Event()
        real = running_app.service._fit_fn

        def slow(trace, params):
            slow_started.set()
            time.sleep(0.8)
            from app.fitting import _core_fit

            return (real or _core_fit)(trace, params)

        monkeypatch.setattr(running_app.service, "_fit_fn", slow)
        before = sess.result
        sess.gui.damping.value = 4000.0
        assert slow_started.wait(5)
        assert sess.result is before, "the old fit stays until the new one arrives"
        assert sess.gui.progress.visible and "refitting" in sess.gui.status.content
        settle(sess)
        assert sess.result is not before and sess.result.params["damping"] == 4000.0
        assert not sess.gui.progress.visible
    finally:
        client.close()


def test_invalid_setting_is_rejected_and_control_recovers(session):
    before = session.result
    session.gui.damping.value = -5.0
    settle(session)
    assert session.result is before
    title, body = session.notifications[-1]
    assert "rejected" in title.lower() and "damping" in body
    assert session.gui.damping.value == before.params["damping"], "the box goes back to the last valid value"
    session.gui.damping.value = 4321.0  # a later valid change works (it used to fail with 'got 0.0')
    settle(session)
    assert session.result.params["damping"] == 4321.0


def test_solver_failure_is_named_and_the_fit_kept(session, monkeypatch):
    """A CiliaSolverError is the solver's, not an internal error: said so, last fit kept."""
    import app.fitting as fitting
    import app.ranking as ranking
    from cilia_core.errors import CiliaSolverError

    def failing(*args, **kwargs):
        raise CiliaSolverError("smooth law: bounded least squares failed: test")

    before = session.result
    monkeypatch.setattr(session.fit.service, "_fit_fn", None)
    monkeypatch.setattr(fitting, "_core_fit", failing)
    session.gui.damping.value = 4567.0
    settle(session)
    assert session.result is before
    title, body = session.notifications[-1]
    assert title == "Fit failed: a solver did not succeed", title
    assert "bounded least squares failed: test" in body and "last valid settings are back" in body
    assert session.gui.damping.value == before.params["damping"]
    monkeypatch.setattr(ranking, "diagnose", failing)
    session.ranking.rank()
    wait_ranking(session)
    title, body = session.notifications[-1]
    assert title == "Ranking failed: a solver did not succeed" and "failed: test" in body, title
    assert not session.ranking.rank_button.disabled


def test_smooth_law_harmonics_reach_the_fit(session):
    """The Model tab's M is the smooth law's: live only under it, passed to fit, in the
    status line and the history; out of range refused; the free law's fit ignores it."""
    g = session.gui
    assert session.params.control == "free" and g.n_harmonics.disabled
    session.set_controls(control="smooth")
    settle(session)
    assert not g.n_harmonics.disabled and session.result.params["n_harmonics"] == 2
    two = session.result
    g.n_harmonics.value = 5
    settle(session)
    assert session.params.n_harmonics == 5 and session.result.params["n_harmonics"] == 5
    assert session.result.identification.n_params > two.identification.n_params
    assert "law smooth M=5" in g.status.content
    assert session.fit.history[-1].label == "M 2→5", session.fit.history[-1].label
    before = session.result
    g.n_harmonics.value = 13  # past the slider's own max (a crafted message)
    settle(session)
    assert session.result is before and g.n_harmonics.value == 5
    assert "M harmonics" in session.notifications[-1][1] and "1…12" in session.notifications[-1][1]
    session.set_controls(control="free")
    settle(session)
    assert g.n_harmonics.disabled and "M=" not in g.status.content


def test_typed_values_obey_the_slider_range(session):
    before = session.result
    session.gui.n_intervals.value = 300
    settle(session)
    assert session.result is before and session.gui.n_intervals.value == before.n_intervals
    assert "2…250" in session.notifications[-1][1]


def test_fps_change_rereads_the_current_file(session, tmp_path):
    path = write_frames(tmp_path / "frames.csv")
    session.gui.fps.value = 300.0
    assert session.on_upload(path.name, path.read_bytes())
    settle(session)
    period = session.result.period
    session.gui.fps.value = 600.0  # no new upload: the same file is read again
    settle(session)
    assert session.result.period == pytest.approx(period / 2, rel=1e-6)
    assert "600 fps" in session.gui.trace_md.content


def test_bad_upload_keeps_trace_and_fit(session):
    trace, result = session.trace, session.result
    ok = session.on_upload("broken.csv", b"time,phi_1\n0,0.1\n0,0.2\n")
    assert not ok
    title, body = session.notifications[-1]
    assert "broken.csv" in title and "kept" in body
    assert "/tmp" not in body, "temporary paths are not shown to the user"
    ok = session.on_upload("empty.csv", b"")
    assert not ok and "empty" in session.notifications[-1][0].lower()
    settle(session)
    assert session.trace is trace and session.result is result


def test_upload_that_cannot_be_fitted_keeps_trace(session):
    trace, result = session.trace, session.result
    content = b"time,phi_1,phi_2\n0,0,0\n0.001,0,0\n0.002,0,0\n0.003,0,0\n"  # no beat
    session.on_upload("tiny.csv", content)
    settle(session)
    assert session.trace is trace and session.result is result
    title, body = session.notifications[-1]
    assert title == "Could not fit this trace" and "kept" in body
    assert session.gui.n_rods.value == result.c.shape[1]


def test_good_upload_replaces_trace(session, tmp_path):
    session.gui.effect_boxes["fluid_drag"].value = True
    settle(session)
    assert session.params.effects == ("fluid_drag",)
    path = write_angle_table(tmp_path / "beat8.csv", n_rods=8)
    assert session.on_upload(path.name, path.read_bytes())
    settle(session)
    assert session.trace.source == "beat8.csv"
    assert session.result.c.shape[1] == 8
    assert session.gui.n_rods.value == 8
    assert "beat8.csv" in session.gui.trace_md.content
    assert session.gui.c_rods.value == "1, 2, 4, 8", "rods for c(t) follow the new trace"
    assert session.result.to_json()["params"]["source"] == "beat8.csv"
    assert session.params.effects == (), "the old trace's effects are not the new trace's baseline"
    assert session.history[-1].label.startswith("beat8.csv")


def test_units_are_shown_and_pixel_size_is_used(session, tmp_path):
    """Issue 3: the app shows the trace's units, pixel size and frame rate."""
    assert "units um" in session.gui.trace_md.content and "fps" in session.gui.trace_md.content
    path = write_frames(tmp_path / "pixels.csv")
    session.gui.fps.value = 300.0
    session.gui.pixel_size.value = 0.1
    assert session.on_upload(path.name, path.read_bytes())
    settle(session)
    text = session.gui.trace_md.content
    assert "pixel size 0.1 µm" in text and "300 fps" in text and "cilium 10 µm" in text


def test_downloads(session):
    session.send_download("json")
    name, payload = session.downloads[-1]
    assert name.endswith("_fit.json")
    data = json.loads(payload)
    assert len(data["K"]) == session.result.c.shape[1]
    session.send_download("csv")
    name, payload = session.downloads[-1]
    text = payload.decode()
    assert name.endswith(".csv") and "\nquantity,rod,phase,value\n" in text
    assert "# n_intervals: " in text
    assert "\nc,1," in text and "\nK,1,," in text
    session.send_download("html")
    name, payload = session.downloads[-1]
    assert name.endswith(".html") and b"__VISER_EMBED_DATA__" in payload
    assert len(payload) > 100_000


def test_csv_download_round_trips(session):
    import io

    import pandas as pd

    session.send_download("csv")
    table = pd.read_csv(io.BytesIO(session.downloads[-1][1]), comment="#")
    r = session.result
    c = table[table.quantity == "c"].pivot(index="phase", columns="rod", values="value")
    np.testing.assert_allclose(c.to_numpy(), r.c, rtol=1e-8)
    k = table[table.quantity == "K"].sort_values("rod")["value"].to_numpy()
    np.testing.assert_allclose(k, r.K, rtol=1e-8)
    sim = table[table.quantity == "phi_sim"].pivot(index="phase", columns="rod", values="value")
    assert sim.shape == r.phi_sim.shape


def test_playback_moves_phase_and_slider(session):
    session.gui.speed.value = 2.0
    session.toggle_play()
    assert session.playing and session.gui.play.label == "Pause"
    p0 = session.phase
    time.sleep(0.4)
    session.toggle_play()
    assert not session.playing and session.gui.play.label == "Play"
    assert session.phase != p0
    time.sleep(0.3)  # a frame being drawn when play stopped still lands (slow under load)
    assert abs(session.gui.phase_slider.value - round(session.phase, 3)) < 0.1


def test_phase_slider_and_colouring(session):
    for mode in session.gui.colour_by.options:
        session.gui.colour_by.value = mode
        session.gui.phase_slider.value = 0.37
        assert session.gui.colour_key.visible == (mode != "chain colour")
    assert session.phase == pytest.approx(0.37)
    assert session.gui.plot_phase.value == pytest.approx(0.37), "the figures' phase follows"
    session.gui.plot_phase.value = 0.6
    assert session.phase == pytest.approx(0.6) and session.gui.phase_slider.value == pytest.approx(0.6)
    assert session.plots_worker.wait_idle(WAIT)
    assert session.figs["c_map"].figure.layout.shapes[0].x0 == pytest.approx(0.6)
    session.gui.show_simulated.value = False
    assert not session.scene.simulated.visible


def test_rod_choice_changes_phi_plot(session):
    y1 = np.array(session.figs["phi"].figure.data[1].y)
    session.gui.plot_rod.value = 5
    assert not np.allclose(np.array(session.figs["phi"].figure.data[1].y), y1)
    assert "Rod 5" in session.figs["phi"].figure.layout.title.text


def test_sessions_are_isolated(running_app, tmp_path):
    ca, a = open_session(running_app)
    cb, b = open_session(running_app)
    try:
        assert a.client.client_id != b.client.client_id
        assert a.gui.n_rods is not b.gui.n_rods
        b_trace, b_result = b.trace, b.result
        path = write_angle_table(tmp_path / "mine.csv", n_rods=6)
        assert a.on_upload(path.name, path.read_bytes())
        settle(a)
        a.gui.n_intervals.value = 12
        settle(a)
        assert a.trace.source == "mine.csv" and a.result.c.shape == (12, 6)
        assert b.trace is b_trace and b.result is b_result
        assert b.gui.n_intervals.value == FAST.n_intervals
        assert b.history == b.history[:1]
    finally:
        ca.close()
        cb.close()


def test_disconnect_closes_session(running_app):
    client, sess = open_session(running_app)
    cid = sess.client.client_id
    client.close()
    deadline = time.monotonic() + 10
    while cid in running_app.sessions and time.monotonic() < deadline:
        time.sleep(0.05)
    assert cid not in running_app.sessions
    assert sess._closed.is_set()


# ------------------------------------------------------ effects (issue 4)
RANK_WAIT = 240.0  # a trajectory-space diagnosis of 8 rods takes 20-120 s on 2 loaded cores


def wait_ranking(sess: Session) -> None:
    time.sleep(0.05)
    assert sess.ranking.worker.wait_idle(RANK_WAIT)


def test_rank_add_and_follow_the_trace(session, tmp_path, monkeypatch):
    """hidden_3 (quadratic damping hidden): ranked first and significant; adding it keeps the
    chosen law and lowers the held-out error; the fit's law does not make the ranking stale,
    b does; a new trace clears it. One test, so the suite runs two diagnoses, not four.

    The panel's flow is what is tested here: the candidates are two (the hidden effect and
    a rival), which keeps the diagnoses real and short; every effect on every shipped beat
    is tests/test_diagnose.py's, and the browser test ranks all six."""
    import app.ranking as ranking
    from app.teach import SAMPLE_DIR

    real = ranking.diagnose
    monkeypatch.setattr(ranking, "diagnose", lambda *a, **kw: real(
        *a, **{**kw, "candidates": ("quadratic_damping", "cubic_stiffness")}))

    assert session.load_file(SAMPLE_DIR / "hidden_3.csv")
    settle(session)
    assert session.trace.source == "hidden_3.csv"
    panel = session.ranking
    panel.rank()
    wait_ranking(session)
    diag = panel.diagnosis
    assert diag is not None and not panel.stale
    top = diag.ranking[0]
    assert top.effect == "quadratic_damping" and top.kind == "effect" and top.significant
    assert diag.best is not None and diag.best.effect == "quadratic_damping"
    assert set(panel.add_buttons) == {s.effect for s in diag.ranking if s.kind == "effect"}
    text = panel.ranking_md.content
    assert f"**Control law:** {diag.control['label']} (" in text and diag.error_metric[:40] in text
    assert "held-out error" in text and "confounded with" in text
    assert "**Verdicts:** UNCALIBRATED" in text and "p (Holm)" in text
    controls = [s for s in diag.ranking if s.kind == "control"]
    assert all(s.effect in text and s.effect not in panel.add_buttons for s in controls)
    assert ("Diagnosis ok" in text) == diag.ok
    assert "**Coefficients:**" not in text  # the smooth law: no caveat on them
    # the size of each candidate, with its ± and what that ± is
    assert "coefficients (±)" in text and f"| {top.coefficient_text()} |" in text
    assert f"b2={top.coefficients['b2']:.4g}±" in text
    assert "Gauss–Newton error" in text  # an uncalibrated ranking: the search's own ±
    # why each effect is (not) significant, in words that name the test it failed
    assert "**Why (not) significant:**" in text
    assert f"- **{top.effect}:** passes the screen (uncalibrated: no p-value): ΔIC" in text
    other = next(s for s in diag.ranking if s.kind == "effect" and s.effect != top.effect)
    assert f"- **{other.effect}:** {html.escape(other.verdict)}" in text and other.verdict
    noted = replace(diag, ranking=[replace(top, coefficient_note="fitted with a <free> law")]
                    + diag.ranking[1:])
    panel._draw(noted)  # a free-law effect's caveat (tests/test_diagnose.py makes a real one)
    assert "**Coefficients:**\n\n- fitted with a &lt;free&gt; law" in panel.ranking_md.content
    # an effect the best one explains (the stepwise test): the table says so
    panel._draw(replace(diag, ranking=[replace(s, explained_by=(top.effect,)) if s is other else s
                                       for s in diag.ranking]))
    assert f"| no (explained by {top.effect}) |" in panel.ranking_md.content
    # one the stepwise rerun could not judge, and the failed rerun's problem
    unjudged = {"given": [top.effect], "judged": False, "why_not_judged": "the diagnosis failed"}
    panel._draw(replace(diag, ranking=[replace(s, beyond=unjudged) if s is other else s
                                       for s in diag.ranking],
                        problems=[Problem("stepwise_failed", f"{other.effect} could not be judged")]))
    assert f"| no (not judged beyond {top.effect}) |" in panel.ranking_md.content
    assert "Diagnosis not ok: 1 problem" in panel.ranking_md.content
    assert f"`stepwise_failed`: {other.effect} could not be judged" in panel.ranking_md.content
    panel._draw(diag)
    panel.add(top.effect)
    wait_ranking(session)
    settle(session)
    added = panel.diagnosis
    assert added.control["label"] == top.law, "adding an effect keeps the law it was scored with"
    b2 = added.coefficients[top.effect]["b2"]
    assert f"{top.effect} b2={b2:.4g})" in panel.ranking_md.content, "the added effect's size is shown"
    entries = added.history.entries
    assert len(entries) == 2 and top.effect in entries[-1].model
    assert entries[-1].error < entries[0].error, "adding the best effect lowers the error"
    assert top.effect not in panel.add_buttons
    assert panel.diag_plot is not None and len(panel.diag_plot.figure.data[0].y) == 2
    assert top.effect in panel.diag_md.content
    assert not panel.stale, "the fit took the effect too, so the ranking still matches"
    # The fit's law and L are not the ranking's (it chooses its own): not stale.
    session.set_controls(control="smooth" if session.params.control == "free" else "free")
    settle(session)
    assert not panel.stale and "Stale" not in panel.ranking_md.content
    session.gui.damping.value = 4000.0
    settle(session)
    assert panel.stale and "Stale" in panel.ranking_md.content
    assert all(b.disabled for b in panel.add_buttons.values())
    path = write_angle_table(tmp_path / "other.csv", n_rods=8)
    assert session.on_upload(path.name, path.read_bytes())
    settle(session)
    assert panel.diagnosis is None and not panel.add_buttons, "a new trace clears the old ranking"
    assert "other.csv" in panel.ranking_md.content
    assert len(session.history) == 1, "the history is kept per trace and N"


def test_run_ranking_reports_progress_and_cancels_for_real():
    """The core's progress reaches the panel's callback; setting cancel stops the core."""
    import app.ranking as ranking
    from app.teach import SAMPLE_DIR

    trace = load_trace_file(SAMPLE_DIR / "hidden_2.csv")
    cancel = threading.Event()
    seen: list[tuple[float, str]] = []

    def progress(fraction: float, text: str) -> None:
        seen.append((fraction, text))
        if len(seen) >= 3:  # the core is at work: stop it
            cancel.set()

    t0 = time.monotonic()
    with pytest.raises(ranking.RankingCancelled):
        ranking.run_ranking(trace, FitParams(n_rods=6), progress=progress, cancel=cancel)
    assert len(seen) >= 3 and any(0.0 < f < 1.0 for f, _ in seen)
    assert time.monotonic() - t0 < RANK_WAIT


def test_ranking_can_be_cancelled(session, monkeypatch):
    import app.ranking as ranking

    gate = threading.Event()
    real = ranking.diagnose

    def slow(*args, **kwargs):
        gate.wait(20)
        return real(*args, **kwargs)

    monkeypatch.setattr(ranking, "diagnose", slow)
    panel = session.ranking
    panel.rank()
    assert panel.cancel_button.visible and panel.progress.visible and panel.rank_button.disabled
    time.sleep(1.2)
    assert "s ·" in panel.progress_md.content, "the progress text says what runs and for how long"
    panel.cancel()
    assert not panel.cancel_button.visible and not panel.rank_button.disabled, "the button is back at once"
    gate.set()
    wait_ranking(session)
    assert panel.diagnosis is None, "a cancelled ranking's result is dropped"
    assert session.result is not None


def test_calibrate_box_asks_the_core_for_a_calibrated_ranking(session, monkeypatch):
    """The Effects tab's Calibrate and Detectability boxes reach diagnose; off by default.

    Issue 13: the ranking shows p-values and detectability, and says in words what this
    diagnosis could and could not have found in this trace.
    """
    import app.ranking as ranking

    seen = []
    real = ranking.diagnose

    def spy(*args, **kwargs):
        seen.append((kwargs.get("calibrate"), kwargs.get("detect")))
        kwargs.update(candidates=("quadratic_damping",), control="smooth", law_size=2, n_null=4,
                      detect_replicates=4)
        return real(*args, **kwargs)

    monkeypatch.setattr(ranking, "diagnose", spy)
    from app.teach import SAMPLE_DIR

    # hidden_2: the smooth law and no effect, 0.15°; a model that reproduces its beat
    assert session.load_file(SAMPLE_DIR / "hidden_2.csv")
    settle(session)
    panel = session.ranking
    assert panel.calibrate_box.value is False and panel.detect_box.value is False
    panel.calibrate_box.value = True
    panel.detect_box.value = True
    panel.rank()
    wait_ranking(session)
    assert seen == [(True, True)]
    text = panel.ranking_md.content
    assert "**Verdicts:** calibrated" in text and "UNCALIBRATED" not in text, text
    assert "found (80%) above" in text
    words = panel.diagnosis.ranking[0].detectability
    assert words.startswith("quadratic damping"), words
    assert "not found by this diagnosis" in words or "found even at" in words, words
    assert words in text, "the detectability is said in words in the Effects tab"
    if not panel.diagnosis.ranking[0].significant:
        assert "Nothing is significant. What this diagnosis could and could not have found in this trace" in text


def test_what_it_could_show_speaks_of_the_diagnosis_not_of_the_data():
    """Each branch of the Effects tab's detectability words names this diagnosis's test.

    The data may hold more than the test finds (the Cramér–Rao bound, README), so no
    branch may say that the trace "cannot show" an effect.
    """
    from types import SimpleNamespace as NS

    from app.ranking import what_it_could_show

    def diag(words: str, significant: bool) -> NS:
        return NS(ranking=[NS(kind="control", detectability="", significant=False),
                           NS(kind="effect", detectability=words, significant=significant)])

    plain = what_it_could_show(diag("", False))
    assert plain.startswith("**Nothing is significant.** That may mean the effects are absent, or that "
                            "this diagnosis could not find them in this trace: tick *Calibrate*"), plain
    words = "quadratic damping below b2 ≈ 176 is not found by this diagnosis in this trace"
    nothing = what_it_could_show(diag(words, False))
    assert nothing == ("**Nothing is significant. What this diagnosis could and could not have found in "
                       f"this trace:**\n\n- {words}")
    found = what_it_could_show(diag(words, True))
    assert found == f"**What this diagnosis can find in this trace:**\n\n- {words}"
    assert what_it_could_show(diag("", True)) == ""
    for text in (plain, nothing, found):
        assert "trace could" not in text and "show it" not in text, text


# ---------------------------------------------------------- teacher (issue 14)
def test_teacher_presets_walk_through_the_story(session):
    teacher = session.teacher
    teacher.preset("3 · What if the stiffness were constant?")
    settle(session)
    assert session.params.control == "smooth" and "law smooth" in session.gui.status.content
    assert session.gui.colour_key.visible, "colour by K shows its scale"
    teacher.preset("4 · Hidden-effect exercise")
    settle(session)
    assert session.trace.source == "hidden_1.csv" and session.ranking.diagnosis is None
    assert "/" not in session.gui.trace_md.content.split("`")[1], "the file's name only, no server path"
    teacher.show_answer()
    assert "fluid_drag" in teacher.text.content
    teacher.set_large(True)
    assert session.font > 13 and "font-size" in session.gui.style.content
    assert session.figs["c_map"].figure.layout.font.size == session.font
    session.full_screen()
    teacher.set_large(False)


def test_problems_time_unit_and_fourier_download(session, tmp_path):
    """Issue 11: problems in the status line and Data tab, a time-unit control, Fourier zip."""
    import io
    import zipfile

    from cilia_core.handtrace import hand_trace

    assert session.result.ok and "ok</span>" in session.gui.status.content
    path = tmp_path / "hand.csv"
    hand_trace(n_frames=17, seed=1).write(path)
    session.gui.fps.value = 0.0
    session.gui.time_unit.value = "auto"
    assert session.on_upload(path.name, path.read_bytes())
    settle(session)
    assert not session.result.ok
    assert "units_assumed" in session.gui.status.content and "#c92a2a" in session.gui.status.content
    assert "`units_assumed`" in session.gui.problems_md.content
    assert "frames" in session.gui.problems_md.content
    session.send_download("csv")
    text = session.downloads[-1][1].decode()
    assert "# time_unit: frames" in text and "# problem: units_assumed" in text and "period_s" not in text
    session.gui.time_unit.value = "ms"
    assert session.on_upload(path.name, path.read_bytes())
    settle(session)
    assert session.result.time_unit == "s" and "units_assumed" not in session.gui.status.content
    assert "period 52" in session.gui.problems_md.content
    session.send_download("fourier")
    name, payload = session.downloads[-1]
    assert name.endswith("_fourier.zip")
    with zipfile.ZipFile(io.BytesIO(payload)) as zf:
        assert sorted(zf.namelist()) == sorted(f"hand_{k}_coeffs.dat" for k in
                                               ("x_cos", "x_sin", "y_cos", "y_sin"))


def test_refine_runs_reach_the_core_and_a_bad_value_is_refused(session, monkeypatch):
    """Refine runs (0 = off, the default) and *Refine method* (lm, the default) reach
    diagnose as ``refine`` and ``refine_method``; a value that is not a whole number in
    0…1000, or a method that is not a choice (a crafted client can send either; viser itself
    rounds a fraction to the step), is refused by name and no ranking starts."""
    import app.ranking as ranking

    seen = []
    real = ranking.diagnose

    def spy(*args, **kwargs):
        seen.append(kwargs.get("refine") if kwargs.get("refine_method") == "lm"
                    else (kwargs.get("refine"), kwargs.get("refine_method")))
        kwargs.update(candidates=("quadratic_damping",), control="smooth", law_size=2)
        return real(*args, **kwargs)

    monkeypatch.setattr(ranking, "diagnose", spy)
    from app.teach import SAMPLE_DIR

    assert session.load_file(SAMPLE_DIR / "hidden_2.csv")
    settle(session)
    panel = session.ranking
    assert panel.refine_box.value == 0
    for bad in (-1, 1001):
        panel.refine_box.value = bad
        panel.rank()
        title, body = session.notifications[-1]
        assert title == "Could not rank effects" and f"got {bad}" in body and "0…1000" in body, body
        assert not panel.rank_button.disabled, "nothing started"
    assert seen == []
    panel.refine_box.value = 2
    panel.rank()
    wait_ranking(session)
    assert seen == [2]
    assert panel.diagnosis.params["refine"] == 2
    assert "**Controls:** refined by output error" in panel.ranking_md.content
    assert "(lm, at most 2 runs each)" in panel.ranking_md.content
    panel.refine_dd.value = "newton"
    panel.rank()
    title, body = session.notifications[-1]
    assert title == "Could not rank effects" and "'newton'" in body and "'chord'" in body, body
    assert seen == [2], "nothing started"
    panel.refine_dd.value = "chord"
    panel.refine_box.value = 4
    panel.rank()  # the chord form refines smooth laws only, and the ladder is "auto"
    title, body = session.notifications[-1]
    assert title == "Could not rank effects" and "smooth laws only" in body, body
    assert seen == [2], "nothing started"
    panel.ladder_dd.value = "smooth"
    panel.rank()
    wait_ranking(session)
    assert seen == [2, (4, "chord")]
    assert panel.diagnosis.params["refine_method"] == "chord"
    assert "(chord, at most 4 runs each)" in panel.ranking_md.content
    assert "chord steps at a fixed damping, at most 4 training runs" in panel.diagnosis.error_metric


def test_control_laws_choice_reaches_the_core_and_a_bad_one_is_refused(session, monkeypatch):
    """*Law ladder* (auto, the default) reaches diagnose as ``control``: "smooth" scores the
    smooth ladder only, and the table says so; a name that is not a choice (a crafted
    client) is refused by name and no ranking starts."""
    import app.ranking as ranking

    seen, texts = [], []
    real, real_report = ranking.diagnose, ranking._Job.report

    def spy(*args, **kwargs):
        seen.append(kwargs.get("control"))
        kwargs.update(candidates=("quadratic_damping",))
        return real(*args, **kwargs)

    def report(job, fraction, text):
        texts.append(text)
        real_report(job, fraction, text)

    monkeypatch.setattr(ranking, "diagnose", spy)
    monkeypatch.setattr(ranking._Job, "report", report)
    from app.teach import SAMPLE_DIR

    assert session.load_file(SAMPLE_DIR / "hidden_2.csv")
    settle(session)
    panel = session.ranking
    assert panel.ladder_dd.value == "auto" and tuple(panel.ladder_dd.options) == ("auto", "smooth", "free")
    panel.ladder_dd.value = "stiff"
    panel.rank()
    title, body = session.notifications[-1]
    assert title == "Could not rank effects" and "'stiff'" in body and "auto, smooth, free" in body, body
    assert not panel.rank_button.disabled and seen == []
    panel.ladder_dd.value = "smooth"
    panel.rank()
    wait_ranking(session)
    assert seen == ["smooth"]
    assert texts[0].startswith("choosing the control law (smooth laws only) and scoring"), texts[0]
    d = panel.diagnosis
    assert d.params["control"] == "smooth" and {s.law for s in d.laws} == {"smooth"}
    assert len(d.laws) > 1 and d.control["law"] == "smooth"
    assert f"lowest IC of the smooth {len(d.laws)} laws scored" in panel.ranking_md.content


def test_functional_and_c_harmonics_reach_the_core_and_bad_ones_are_refused(session, monkeypatch):
    """*Functional* and *c(t) harmonics* reach diagnose as ``functional`` and
    ``law_c_harmonics``; the control-law line says what the chosen law was identified with,
    and an added effect keeps the functional and the law it was scored with. A functional
    that is not a choice (a crafted client), a c(t) law under the free ladder and a
    harmonic count outside 0…8 are refused by name before any ranking starts."""
    import app.ranking as ranking

    seen = []
    real = ranking.diagnose

    def spy(*args, **kwargs):
        seen.append((kwargs.get("functional"), kwargs.get("law_c_harmonics")))
        kwargs.update(candidates=("quadratic_damping",))
        return real(*args, **kwargs)

    monkeypatch.setattr(ranking, "diagnose", spy)
    from app.teach import SAMPLE_DIR

    assert session.load_file(SAMPLE_DIR / "hidden_2.csv")
    settle(session)
    panel = session.ranking
    assert panel.functional_dd.value == "weak" and panel.charm_box.value == 0
    assert tuple(panel.functional_dd.options) == ("weak", "strong", "per-family")
    for setting, bad, words in ((panel.functional_dd, "pointwise", "'pointwise'"),
                                (panel.charm_box, 9, "0…8")):
        good = setting.value
        setting.value = bad
        panel.rank()
        title, body = session.notifications[-1]
        assert title == "Could not rank effects" and words in body, body
        assert not panel.rank_button.disabled and seen == []
        setting.value = good
    panel.ladder_dd.value, panel.charm_box.value = "free", 1
    panel.rank()
    title, body = session.notifications[-1]
    assert title == "Could not rank effects" and "belong to the smooth law" in body, body
    assert seen == []
    panel.ladder_dd.value, panel.functional_dd.value = "smooth", "per-family"
    panel.rank()
    wait_ranking(session)
    assert seen == [("per-family", 1)]
    d = panel.diagnosis
    assert d.params["functional"] == "per-family" and d.params["law_c_harmonics"] == 1
    assert "smooth M=4 c(t) M=1" in {s.label for s in d.laws}
    assert d.control["functional"] == "strong"
    assert "identified pointwise (per-family functional" in panel.ranking_md.content
    panel.add("quadratic_damping")
    wait_ranking(session)
    d2 = panel.diagnosis
    assert d2.effects == ("quadratic_damping",) and d2.params["functional"] == "per-family"
    pair = d._pair_laws["quadratic_damping"]  # the law the effect was scored with, c(t) or not
    assert d2.control["label"] == pair.label and d2.params["law_c_harmonics"] == pair.c_harmonics
