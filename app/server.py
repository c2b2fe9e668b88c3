"""Start the Viser server: one :class:`~app.session.Session` per browser tab."""

from __future__ import annotations

import ipaddress
import signal
import threading
import traceback
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import viser

from . import security
from .fitting import FitParams, FitService
from .loader import cleanup_uploads, hide_paths, sweep_stale_uploads
from .loading import MAX_UPLOAD_BYTES, TraceFile, load_trace_file
from .scene import CAMERA_LOOK_AT, CAMERA_POSITION
from .session import Session
from .uploads import forget_upload, guard_uploads
from .validate import N_INTERVALS_RANGE, N_RODS_RANGE, whole

if TYPE_CHECKING:
    from cilia_core.trace import Trace

SAMPLE_TRACE = Path(__file__).resolve().parent.parent / "sample_data" / "ciliary_beat.csv"


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost``; anything else is reachable by others."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class CiliaApp:
    """A running app: the viser server, the shared fit service and the live sessions."""

    def __init__(
        self,
        trace: Trace,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        params: FitParams | None = None,
        service: FitService | None = None,
        verbose: bool = False,
        source: TraceFile | None = None,
    ) -> None:
        self.trace = trace
        self.source = source  # the file behind ``trace``, re-read when a tab changes its units
        self.default_params = params or FitParams(n_rods=trace.n_rods)
        self.service = service or FitService()
        self.sessions: dict[int, Session] = {}
        self._lock = threading.Lock()
        self._warm = threading.Thread(target=self._prefit, name="cilia-prefit", daemon=True)
        self._warm.start()
        sweep_stale_uploads()  # folders of a server that was killed (SIGKILL) mid-upload
        security.install()  # Origin/Host checks, security headers (see app/security.py)
        self.server = viser.ViserServer(host=host, port=port, label="Cilia Beat Lab", verbose=verbose)
        self.server.initial_camera.position = CAMERA_POSITION
        self.server.initial_camera.look_at = CAMERA_LOOK_AT
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.port}"

    def _prefit(self) -> None:
        # Fit the start trace once, before anyone asks: the first tab (and the thirtieth)
        # then open on a finished fit served from the cache.
        try:
            self.service.fit(self.trace, self.default_params)
        except Exception as exc:  # shown again, per tab, when a session asks
            warnings.warn(f"fitting the start trace failed: {exc}", stacklevel=1)

    def _connect(self, client: viser.ClientHandle) -> None:
        try:
            session = Session(
                client, trace=self.trace, params=self.default_params, service=self.service, source=self.source
            )
        except Exception as exc:  # tell the tab instead of leaving it blank
            traceback.print_exc()
            client.add_notification(
                "Cilia Beat Lab failed to start", hide_paths(f"{type(exc).__name__}: {exc}")
            )
            return
        self._bound_uploads(client, session)
        with self._lock:
            self.sessions[client.client_id] = session

    @staticmethod
    def _bound_uploads(client: viser.ClientHandle, session: Session) -> None:
        """Refuse an oversized upload while it streams; free its bytes once read."""

        def refuse(filename: str, reason: str) -> None:
            name = Path(str(filename) or "upload").name[:80] or "upload"
            session.notify("Upload refused", f"{name}: {reason}; nothing was changed.", color="red")

        guard_uploads(client.gui, limit=MAX_UPLOAD_BYTES, refuse=refuse)
        button = getattr(getattr(session, "gui", None), "upload", None)
        if button is not None:
            impl = button._impl
            impl.update_cb = [_then_forget(cb, button) for cb in impl.update_cb]

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            session = self.sessions.pop(client.client_id, None)
        if session is not None:
            session.close()

    def wait_ready(self, timeout: float = 120.0) -> bool:
        """Block until the start trace is fitted (for scripts and tests)."""
        self._warm.join(timeout)
        return not self._warm.is_alive()

    def stop(self) -> None:
        with self._lock:
            sessions = list(self.sessions.values())
            self.sessions.clear()
        for session in sessions:
            session.close()
        self.server.stop()


def serve(
    trace: str | Path | Trace | None = None,
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    block: bool = True,
    verbose: bool = True,
    n_rods: int | None = None,
    n_intervals: int | None = None,
) -> CiliaApp:
    """Serve the app on ``host:port`` with ``trace`` (default: the shipped sample beat).

    Binding to anything but loopback lets every machine on the network open the app and
    upload files to this computer, so it is allowed but warned about. ``n_rods`` and
    ``n_intervals`` are the settings every new tab starts from (N defaults to the
    trace's own). With ``block=False`` the running :class:`CiliaApp` is returned; call
    ``.stop()`` on it.
    """
    # the Model tab's own ranges, before anything starts: a bad starting value is refused
    # by name here instead of failing every tab's first fit
    if n_rods is not None:
        n_rods = whole("N rods (--rods)", n_rods, *N_RODS_RANGE)
    if n_intervals is not None:
        n_intervals = whole("L intervals (--intervals)", n_intervals, *N_INTERVALS_RANGE)
    if not is_loopback(host):
        warnings.warn(
            f"serving on {host}: anyone who can reach this address can use the app and "
            "upload files to it; use 127.0.0.1 unless you mean to share it",
            UserWarning,
            stacklevel=2,
        )
    if trace is None:
        trace = SAMPLE_TRACE
    source = None
    if isinstance(trace, str | Path):
        source = TraceFile.local(Path(trace))
        trace = load_trace_file(Path(trace))
    if n_intervals is None:  # 50, capped at the trace's frames per beat (as `cilia fit`)
        from cilia_core.pipeline import default_intervals

        n_intervals = default_intervals(trace)[0]
    params = FitParams(n_rods=n_rods or trace.n_rods, n_intervals=n_intervals)
    app = CiliaApp(trace, host=host, port=port, params=params, verbose=verbose, source=source)
    if verbose:
        print(f"Cilia Beat Lab: open {app.url} in a browser (Ctrl+C to stop)")
    if not block:
        return app
    previous = None
    if threading.current_thread() is threading.main_thread():
        # SIGTERM (a service manager, `kill`) ends like Ctrl+C, so the upload folders go.
        previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
        cleanup_uploads()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return app


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _then_forget(cb: Any, button: Any) -> Any:
    """An upload callback that empties the button's value (and frees it) when done."""

    def run(event: Any) -> Any:
        try:
            return cb(event)
        finally:
            forget_upload(button)

    return run


def _main(argv: list[str] | None = None) -> None:
    """``python -m app [TRACE] [--host H] [--port P] [--rods N] [--intervals L]``.

    The same command as ``cilia serve``: one parser (``cilia_core.cli``), the same port
    check and kernel warm-up, and its exit status.
    """
    import sys

    from cilia_core.cli import main

    raise SystemExit(main(["serve", *(sys.argv[1:] if argv is None else argv)]))


if __name__ == "__main__":
    _main()
