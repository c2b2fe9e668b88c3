"""Live budget: slider change → updated fit on screen, N = 20, L = 50, through the real app.

Run: .venv/bin/python benchmarks/bench_live.py [--rounds 8]   (prints a markdown table)

Starts ``python -m app`` on a free 127.0.0.1 port (shipped sample beat, N = 20, L = 49)
in a subprocess and opens one websocket session speaking viser's wire protocol, as a
browser tab does. It then moves the *L intervals* slider to 50 and, for every further
round, nudges *b damping* by one unit (5001, 5002, …) so each change is a fresh fit at
N = 20, L = 50 (the app caches identical settings). Each latency runs from sending the
GUI message to receiving the status line that reports the new fit, so it includes the
websocket round trip, the app's scheduling, the whole ``fit`` (verification included)
and the redraw messages sent before the status. For scale it also times the same ``fit``
in this process. The server is stopped by its PID at the end.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bench_app_load import ViserClient, free_port, stop_server, wait_until_serving  # same folder: shared helpers
from viser import _messages

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 120.0
STATUS = re.compile(r"^\*\*[^*]+\*\* · (N=|fitting)")  # the app's status line, not help text


class Tab(ViserClient):
    """A browser-tab stand-in that tracks the L slider, the b field and the status line."""

    def __init__(self, port: int) -> None:
        self.uuids: dict[str, str] = {}
        super().__init__(port)

    def _handle(self, m: dict) -> None:
        kind, props = m.get("type"), m.get("props", {})
        with self.changed:
            if kind in ("GuiSliderMessage", "GuiNumberMessage") and props.get("label") in ("L intervals", "b damping"):
                self.uuids[props["label"]] = m["uuid"]
            elif kind == "GuiMarkdownMessage" and STATUS.match(props.get("_markdown", "")):
                self.status_uuid, self.status = m["uuid"], props["_markdown"]
            elif kind == "GuiUpdateMessage" and m["uuid"] == self.status_uuid:
                self.status = m["updates"].get("_markdown", self.status)
            else:
                return
            self.changed.notify_all()

    def change(self, label: str, value: float, expect: str) -> float:
        """Set a control; seconds until the status shows a finished fit containing ``expect``."""
        t0 = time.perf_counter()
        self._send(_messages.GuiUpdateMessage(self.uuids[label], {"value": value}))
        if not self.wait_for(lambda: expect in self.status and "refitting" not in self.status, TIMEOUT_S):
            raise TimeoutError(f"no fit showing {expect!r} within {TIMEOUT_S:.0f} s (status: {self.status!r})")
        return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=8, help="refits after the first")
    args = ap.parse_args()

    from app.loading import load_trace_file  # the app's own loader of the sample
    from cilia_core import fit

    sample = load_trace_file(ROOT / "sample_data" / "ciliary_beat.csv")
    fit(sample, n_rods=20, n_intervals=50)  # compile / warm the numba cache
    core = []
    for _ in range(3):
        t0 = time.perf_counter()
        res = fit(sample, n_rods=20, n_intervals=50)
        core.append(time.perf_counter() - t0)

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(
        [sys.executable, "-m", "app", "--host", "127.0.0.1", "--port", str(port), "--rods", "20",
         "--intervals", "49"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    tab = None
    try:
        wait_until_serving(url, server)
        tab = Tab(port)
        if not tab.wait_for(lambda: len(tab.uuids) == 2 and "mean K" in tab.status, TIMEOUT_S):
            raise TimeoutError("the session never showed its first fit")
        if "N=20 L=49 " not in tab.status:
            raise RuntimeError(f"unexpected first fit: {tab.status!r}")
        lat = [tab.change("L intervals", 50, "N=20 L=50 b=5000 ")]
        for k in range(1, args.rounds + 1):
            lat.append(tab.change("b damping", 5000 + k, f"N=20 L=50 b={5000 + k} "))
        shown = tab.status
    finally:
        if tab is not None:
            tab.close()
        stop_server(server)

    warm = lat[1:] or lat
    print("## Live budget: control change → new fit on screen (N = 20, L = 50, sample beat, one tab)\n")
    print("| measure | seconds |\n|---|---|")
    print(f"| first change (L 49 → 50) | {lat[0]:.3f} |")
    print(f"| later changes (b nudged), median of {len(warm)} | {statistics.median(warm):.3f} |")
    print(f"| later changes, min / max | {min(warm):.3f} / {max(warm):.3f} |")
    print(f"| the same `fit` in-process (wall, best of 3) | {min(core):.3f} |")
    print(f"| of which verification | {res.timings['verification']:.3f} |")
    print(f"| app + websocket overhead (median − in-process) | {statistics.median(warm) - min(core):.3f} |")
    print(f"\ntarget ≤ 0.25 s for the whole refit; last status: {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
