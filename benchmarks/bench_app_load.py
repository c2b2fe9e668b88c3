"""Load check of the web app: 20 concurrent sessions, each refitting, on loopback only.

Starts ``python -m app`` on a free 127.0.0.1 port in a subprocess, opens ``--clients``
websocket sessions that speak viser's wire protocol (what a browser tab sends), and in
every session moves the *L intervals* slider to its own value, ``--rounds`` times. It
reports, per refit, the time from the slider message to the status line that shows the
new fit, and how responsive the server stays meanwhile (websocket ping round trips, and
the time to load the page over HTTP). The server is stopped by its PID at the end.

    .venv/bin/python benchmarks/bench_app_load.py [--clients 20] [--rounds 2]
"""

from __future__ import annotations

import argparse
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import msgspec
import viser
import websockets.sync.client
import zstandard
from viser import _messages

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 300.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def decode(frame: bytes) -> list[dict]:
    """Messages of one server→client frame (zstd msgpack header; binary buffers ignored)."""
    size = int.from_bytes(frame[:8], "little")
    compressed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + compressed], size)
    return list(msgspec.msgpack.decode(inner)["messages"])


class ViserClient:
    """A browser-tab stand-in on viser's websocket; subclasses say in ``_handle`` what to track.

    Subclasses set their own attributes before calling ``super().__init__``: the reader
    thread starts here and may deliver messages at once.
    """

    def __init__(self, port: int) -> None:
        self.status_uuid: str | None = None
        self.status = ""
        self.changed = threading.Condition()
        self.ws = websockets.sync.client.connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            max_size=None,
            open_timeout=30,
        )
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
        self._send(camera)
        threading.Thread(target=self._read, daemon=True).start()

    def _send(self, message: _messages.Message) -> None:
        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def _read(self) -> None:
        try:
            while True:
                for m in decode(self.ws.recv()):
                    self._handle(m)
        except Exception:
            return

    def _handle(self, m: dict) -> None:
        raise NotImplementedError

    def wait_for(self, predicate, timeout: float) -> bool:
        with self.changed:
            return self.changed.wait_for(predicate, timeout)

    def close(self) -> None:
        self.ws.close()


def wait_until_serving(url: str, server: subprocess.Popen, timeout_s: float = 60) -> None:
    """Poll ``url`` until the app answers; fail early if the server process died."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            urllib.request.urlopen(url, timeout=1).close()
            return
        except OSError:
            if time.monotonic() > deadline or server.poll() is not None:
                raise RuntimeError("app did not start") from None
            time.sleep(0.2)


def stop_server(proc: subprocess.Popen) -> None:
    """End the app subprocess: SIGINT first, then kill."""
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


class Session(ViserClient):
    """One browser-tab stand-in: finds the L slider and the status line, then refits."""

    def __init__(self, port: int) -> None:
        self.slider: str | None = None
        self.pings: list[float] = []
        self.latencies: list[float] = []
        super().__init__(port)

    def _handle(self, m: dict) -> None:
        kind = m.get("type")
        with self.changed:
            if kind == "GuiSliderMessage" and m["props"].get("label") == "L intervals":
                self.slider = m["uuid"]
            elif (
                kind == "GuiMarkdownMessage" and self.status_uuid is None and m.get("container_uuid") == "root"
            ):  # the status line is the first markdown of the panel
                self.status_uuid, self.status = m["uuid"], m["props"]["_markdown"]
            elif kind == "GuiUpdateMessage" and m["uuid"] == self.status_uuid:
                self.status = m["updates"].get("_markdown", self.status)
            else:
                return
            self.changed.notify_all()

    def ready(self, timeout: float) -> bool:
        return self.wait_for(lambda: self.slider is not None and "mean K" in self.status, timeout)

    def refit(self, n_intervals: int, timeout: float) -> float:
        """Move the slider; seconds until the status shows the finished fit."""
        assert self.slider is not None
        t0 = time.perf_counter()
        self._send(_messages.GuiUpdateMessage(self.slider, {"value": n_intervals}))
        ok = self.wait_for(
            lambda: f"L={n_intervals} " in self.status and "refitting" not in self.status,
            timeout,
        )
        if not ok:
            raise TimeoutError(f"no fit with L={n_intervals} within {timeout:.0f} s")
        dt = time.perf_counter() - t0
        self.latencies.append(dt)
        return dt

    def ping(self) -> None:
        t0 = time.perf_counter()
        if self.ws.ping().wait(10):
            self.pings.append(time.perf_counter() - t0)


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    values = sorted(values)
    return values[min(len(values) - 1, int(round(q * (len(values) - 1))))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(
        [sys.executable, "-m", "app", "--host", "127.0.0.1", "--port", str(port)],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    sessions: list[Session] = []
    try:
        wait_until_serving(url, server)

        t0 = time.perf_counter()
        sessions = [Session(port) for _ in range(args.clients)]
        for s in sessions:
            if not s.ready(TIMEOUT_S):
                raise TimeoutError("a session never showed its first fit")
        t_open = time.perf_counter() - t0
        print(f"{args.clients} sessions open with the sample fitted in {t_open:.2f} s")

        stop = threading.Event()
        http_times: list[float] = []

        def probe() -> None:
            while not stop.is_set():
                for s in sessions[:4]:
                    s.ping()
                t = time.perf_counter()
                urllib.request.urlopen(url, timeout=30).read()
                http_times.append(time.perf_counter() - t)
                stop.wait(0.25)

        prober = threading.Thread(target=probe, daemon=True)
        prober.start()
        errors: list[BaseException] = []

        def run(k: int, s: Session) -> None:
            try:
                for r in range(args.rounds):
                    s.refit(10 + k + 25 * r, TIMEOUT_S)  # distinct settings: no shared cache
            except BaseException as exc:  # reported below
                errors.append(exc)

        t0 = time.perf_counter()
        workers = [threading.Thread(target=run, args=(k, s)) for k, s in enumerate(sessions)]
        for w in workers:
            w.start()
        for w in workers:
            w.join(TIMEOUT_S)
        wall = time.perf_counter() - t0
        stop.set()
        prober.join(10)
        if errors:
            raise errors[0]

        lat = [x for s in sessions for x in s.latencies]
        pings = [x for s in sessions for x in s.pings]
        print(f"{len(lat)} refits ({args.clients} sessions × {args.rounds}) in {wall:.2f} s")
        print(
            f"refit latency (slider → new fit on screen): p50 {pct(lat, 0.5):.2f} s, "
            f"p95 {pct(lat, 0.95):.2f} s, max {max(lat):.2f} s, mean {statistics.mean(lat):.2f} s"
        )
        print(
            f"websocket ping under load: p50 {1e3 * pct(pings, 0.5):.1f} ms, "
            f"max {1e3 * max(pings, default=float('nan')):.1f} ms ({len(pings)} pings)"
        )
        print(
            f"page load (HTTP GET /) under load: p50 {1e3 * pct(http_times, 0.5):.1f} ms, "
            f"max {1e3 * max(http_times, default=float('nan')):.1f} ms"
        )
        return 0
    finally:
        for s in sessions:
            s.close()
        stop_server(server)


if __name__ == "__main__":
    sys.exit(main())
