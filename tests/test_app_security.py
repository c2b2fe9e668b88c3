"""A server a web page cannot drive (issue 12), tested with real handshakes on loopback.

A real viser server runs on 127.0.0.1 (free port); browsers are played by the
``websockets`` client (which sends an ``Origin`` only when told to) and by raw
sockets, so the Host header can be forged as a DNS-rebinding page would.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path

import msgspec
import pytest
import test_app
import viser
import websockets.exceptions
import websockets.sync.client
from test_app import WAIT, open_session, settle, write_angle_table
from viser import _messages

from app import loader, validate
from app.loading import MAX_UPLOAD_BYTES
from app.server import CiliaApp
from cilia_core.errors import CiliaInputError

running_app = test_app.running_app  # the same module-scoped app fixture (one server here)
ROOT = Path(__file__).resolve().parents[1]


def ws_connect(port: int, **kw):
    return websockets.sync.client.connect(
        f"ws://127.0.0.1:{port}",
        subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
        open_timeout=10,
        **kw,
    )


def raw_request(port: int, lines: list[str]) -> tuple[int, dict[str, str]]:
    """Send a hand-written HTTP request; return the status code and headers."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    head = data.split(b"\r\n\r\n", 1)[0].decode("latin-1").split("\r\n")
    status = int(head[0].split()[1])
    headers = {k.strip().lower(): v.strip() for k, _, v in (h.partition(":") for h in head[1:])}
    return status, headers


def upgrade(port: int, host: str, origin: str | None) -> int:
    lines = [
        "GET / HTTP/1.1",
        f"Host: {host}",
        "Upgrade: websocket",
        "Connection: Upgrade",
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==",
        "Sec-WebSocket-Version: 13",
        f"Sec-WebSocket-Protocol: viser-v{viser.__version__}",
    ]
    if origin is not None:
        lines.append(f"Origin: {origin}")
    return raw_request(port, lines)[0]


# ------------------------------------------------------------------ Origin and Host
def test_foreign_origin_is_refused_with_403(running_app):
    with pytest.raises(websockets.exceptions.InvalidStatus) as info:
        ws_connect(running_app.port, origin="http://evil.example")
    assert info.value.response.status_code == 403
    for bad in ("null", f"http://evil.example:{running_app.port}", f"http://127.0.0.1:{running_app.port + 1}",
                f"http://127.0.0.1.evil.example:{running_app.port}", "file://", f"http://user@127.0.0.1:{running_app.port}"):
        assert upgrade(running_app.port, f"127.0.0.1:{running_app.port}", bad) == 403, bad


def test_foreign_host_is_refused_with_403(running_app):
    """DNS rebinding: a page on evil.example whose name now points at 127.0.0.1."""
    port = running_app.port
    assert upgrade(port, f"evil.example:{port}", f"http://evil.example:{port}") == 403
    assert upgrade(running_app.port, f"evil.example:{running_app.port}", None) == 403
    status, _ = raw_request(running_app.port, ["GET / HTTP/1.1", f"Host: evil.example:{running_app.port}"])
    assert status == 403


def test_own_origin_gets_a_session(running_app):
    for origin in (f"http://127.0.0.1:{running_app.port}", f"http://localhost:{running_app.port}"):
        ws = ws_connect(running_app.port, origin=origin)
        ws.close()
    assert upgrade(running_app.port, f"localhost:{running_app.port}", f"http://localhost:{running_app.port}") == 101


def test_http_responses_carry_security_headers(running_app):
    with urllib.request.urlopen(f"http://127.0.0.1:{running_app.port}/", timeout=10) as r:
        h = r.headers
        assert r.status == 200
    assert h["X-Frame-Options"] == "DENY"
    assert h["X-Content-Type-Options"] == "nosniff"
    csp = h["Content-Security-Policy"]
    assert "frame-ancestors 'none'" in csp and "object-src 'none'" in csp
    assert f"ws://127.0.0.1:{running_app.port}" in csp


def test_long_path_segments_are_404_not_500(running_app):
    for path in ("/" + "a" * 300, "/" + "%61" * 300, "/x/" + "b" * 5000, "/" + "é" * 200):
        with pytest.raises(urllib.error.HTTPError) as info:
            urllib.request.urlopen(f"http://127.0.0.1:{running_app.port}{urllib.request.quote(path)}", timeout=10)
        assert info.value.code == 404, path


# ------------------------------------------------------------------ uploads
class Tab:
    """A websocket client with its server-side session, to send crafted messages."""

    def __init__(self, app: CiliaApp) -> None:
        self.client, self.sess = open_session(app)

    def send(self, message: _messages.Message) -> None:
        self.client.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def set(self, handle, value) -> None:
        self.send(_messages.GuiUpdateMessage(handle._impl.uuid, {"value": value}))

    def wait_note(self, count: int, timeout: float = 20.0) -> tuple[str, str]:
        deadline = time.monotonic() + timeout
        while len(self.sess.notifications) <= count:
            assert time.monotonic() < deadline, "no notification"
            time.sleep(0.02)
        return self.sess.notifications[-1]

    def close(self) -> None:
        self.client.close()


@pytest.fixture
def tab(running_app):
    t = Tab(running_app)
    yield t
    t.close()


def start_upload(tab: Tab, size: int, parts: int, name: str = "big.csv") -> str:
    tid = uuid.uuid4().hex
    tab.send(_messages.FileTransferStartUpload(
        source_component_uuid=tab.sess.gui.upload._impl.uuid, transfer_uuid=tid, filename=name,
        mime_type="text/csv", part_count=parts, size_bytes=size))
    return tid


def send_part(tab: Tab, tid: str, index: int, content: bytes) -> None:
    tab.send(_messages.FileTransferPart(source_component_uuid=tab.sess.gui.upload._impl.uuid, transfer_uuid=tid,
                                        part_index=index, content=content))


def test_oversized_upload_is_refused_before_it_is_buffered(tab):
    states = tab.client_gui_states = tab.sess.client.gui._current_file_upload_states
    n = len(tab.sess.notifications)
    size = 100 * 1024 * 1024
    tid = start_upload(tab, size, math.ceil(size / (512 * 1024)))
    title, body = tab.wait_note(n)
    assert title == "Upload refused" and "limit" in body and "big.csv" in body
    send_part(tab, tid, 0, b"x" * 512 * 1024)  # parts of a refused upload are dropped
    time.sleep(0.3)
    assert tid not in states


def test_upload_lying_about_its_size_is_dropped_while_streaming(tab):
    states = tab.sess.client.gui._current_file_upload_states
    n = len(tab.sess.notifications)
    tid = start_upload(tab, 600_000, 2, name="liar.csv")
    part = b"1" * (512 * 1024)
    send_part(tab, tid, 0, part)
    deadline = time.monotonic() + 10
    while tid not in states or states[tid]["transferred_bytes"] == 0:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    send_part(tab, tid, 1, part)  # 1 MiB in all, more than the 600 kB declared
    title, body = tab.wait_note(n)
    assert title == "Upload refused" and "declared" in body
    assert tid not in states
    assert tab.sess.gui.upload.value.content == b""


def test_upload_over_the_limit_by_parts_is_refused(tab):
    """A client declaring the full limit but sending more is cut off at the limit."""
    states = tab.sess.client.gui._current_file_upload_states
    n = len(tab.sess.notifications)
    parts = MAX_UPLOAD_BYTES // (512 * 1024)
    tid = start_upload(tab, MAX_UPLOAD_BYTES, parts + 1, name="many.csv")
    for i in range(parts + 1):
        send_part(tab, tid, i, b"2" * (512 * 1024 + (1 if i == parts else 0)))
        if len(tab.sess.notifications) > n:
            break
    title, _ = tab.wait_note(n)
    assert title == "Upload refused" and tid not in states


def test_good_upload_through_the_websocket_then_memory_is_released(tab, tmp_path):
    data = write_angle_table(tmp_path / "beat6.csv", n_rods=6).read_bytes()
    chunk = 512 * 1024
    parts = [data[i : i + chunk] for i in range(0, len(data), chunk)]
    tid = start_upload(tab, len(data), len(parts), name="beat6.csv")
    for i, p in enumerate(parts):
        send_part(tab, tid, i, p)
    deadline = time.monotonic() + WAIT
    while tab.sess.trace.source != "beat6.csv":
        assert time.monotonic() < deadline, tab.sess.notifications[-3:]
        time.sleep(0.05)
    settle(tab.sess)
    assert tab.sess.result.c.shape[1] == 6
    assert tab.sess.gui.upload.value.content == b"", "the upload's bytes are not kept"
    assert not any("/tmp" in b or "cilia-upload" in b for _, b in tab.sess.notifications)


# ------------------------------------------------------------------ crafted GUI values
def test_crafted_gui_values_cannot_break_a_tab(tab):
    sess = tab.sess
    before = sess.result
    crafted = [
        (sess.gui.phase_slider, float("nan")),
        (sess.gui.phase_slider, float("inf")),
        (sess.gui.n_rods, 1),
        (sess.gui.n_rods, 10**9),
        (sess.gui.n_intervals, -5),
        (sess.gui.damping, float("nan")),
        (sess.gui.damping, -1.0),
        (sess.gui.stiffness_max, float("inf")),
        (sess.gui.smoothing_auto, False),
        (sess.gui.smoothing_log, 1e308),
        (sess.gui.control, "nonsense"),
        (sess.gui.n_harmonics, 0),
        (sess.gui.n_harmonics, 10**6),
    ]
    for handle, value in crafted:
        good = handle.value
        n = len(sess.notifications)
        tab.set(handle, value)
        if handle is sess.gui.smoothing_auto:
            settle(sess)
            continue
        title, body = tab.wait_note(n)
        assert "refused" in title.lower() or "refused" in body, (title, body)
        handle.value = good  # what the user (or the control's revert) does next
    # A crafted max does not widen the range either (viser refuses the prop; N is checked).
    tab.send(_messages.GuiUpdateMessage(sess.gui.n_rods._impl.uuid, {"max": 10**9}))
    n = len(sess.notifications)
    tab.set(sess.gui.n_rods, 5000)
    assert "N rods" in tab.wait_note(n)[1]
    sess.gui.n_rods.value = 10
    settle(sess)
    p = sess.params  # only valid settings reached a fit (unticking auto smoothing did)
    assert (p.n_rods, p.n_intervals, p.damping, p.control) == (10, 20, 5000.0, "free")
    assert math.isinf(p.stiffness_max) and (p.smoothing is None or math.isfinite(p.smoothing))
    # The tab still works: valid values refit and redraw.
    for handle, value in ((sess.gui.smoothing_log, -6.0), (sess.gui.n_intervals, 12)):
        tab.set(handle, value)
    deadline = time.monotonic() + WAIT
    while sess.result is before or sess.result.c.shape[0] != 12:
        assert time.monotonic() < deadline, sess.notifications[-3:]
        time.sleep(0.05)
    settle(sess)
    tab.set(sess.gui.phase_slider, 0.25)
    time.sleep(0.3)
    assert sess.phase == pytest.approx(0.25)
    sess.draw_scene(phase=0.5)
    with pytest.raises(CiliaInputError):
        sess.draw_scene(phase=float("nan"))


# ------------------------------------------------------------------ validation, pure
def test_validate_fit_settings_ranges():
    ok = dict(n_rods=10, n_intervals=20, damping=5000.0, stiffness_max=0.0, smoothing_auto=True,
              smoothing_log=-6.0, control="free", effects={})
    p = validate.fit_settings(**ok)
    assert p.n_rods == 10 and math.isinf(p.stiffness_max) and p.smoothing is None
    assert validate.fit_settings(**{**ok, "smoothing_auto": False}).smoothing == pytest.approx(1e-6)
    for key, bad, control in [("n_rods", 1, "N rods"), ("n_rods", 2.5, "N rods"), ("n_rods", float("nan"), "N rods"),
                              ("n_intervals", 10**6, "L intervals"), ("damping", 0.0, "b damping"),
                              ("damping", "1", "b damping"), ("stiffness_max", -1.0, "C bound"),
                              ("smoothing_log", 1e308, "log10 λ"), ("smoothing_auto", "yes", "Smoothing auto"),
                              ("control", "x", "Control law"), ("effects", {"fluid_drag": "on"}, "effect"),
                              ("n_harmonics", 0, "M harmonics"), ("n_harmonics", 2.5, "M harmonics"),
                              ("n_harmonics", True, "M harmonics")]:
        with pytest.raises(CiliaInputError, match=control):
            validate.fit_settings(**{**ok, key: bad})
    assert validate.phase(1.25) == pytest.approx(0.25)
    assert validate.rod(float("nan"), 8) == 1 and validate.rod(99, 8) == 8
    assert validate.upload_options(0.0, 0.0) == (None, None)
    with pytest.raises(CiliaInputError, match="fps"):
        validate.upload_options(float("inf"), 0.0)


# ------------------------------------------------------------------ temp files
def test_stale_upload_folders_are_swept(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f"cilia-upload-{dead.pid}-abc"
    live = tmp_path / f"cilia-upload-{os.getpid()}-def"
    old = tmp_path / "cilia-upload-xyz"
    for d in (stale, live, old):
        d.mkdir()
        (d / "upload.csv").write_text("x")
    os.utime(old, (time.time() - 7200, time.time() - 7200))
    removed = loader.sweep_stale_uploads(tmp_path)
    assert sorted(removed) == sorted([stale.name, old.name])
    assert live.exists() and not stale.exists() and not old.exists()


def test_upload_folders_go_on_sigterm(tmp_path):
    """A server stopped by SIGTERM mid-load leaves no upload folder behind."""
    script = tmp_path / "serve.py"
    script.write_text(
        "import sys\n"
        "from app import loader, server\n"
        "cm = loader.upload_dir(); d = cm.__enter__()\n"
        "(d / 'upload.csv').write_text('half-read upload')\n"
        "print(d, flush=True)\n"
        "server.serve(sys.argv[1], host='127.0.0.1', port=0, verbose=False, n_rods=6, n_intervals=8)\n"
    )
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    proc = subprocess.Popen([sys.executable, str(script), str(ROOT / "sample_data" / "hidden_2.csv")], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        folder = Path(proc.stdout.readline().strip())
        assert folder.exists() and folder.name.startswith("cilia-upload-")
        time.sleep(3.0)  # serving
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert not folder.exists()
    assert not list(Path(tempfile.gettempdir()).glob(f"cilia-upload-{proc.pid}-*"))
