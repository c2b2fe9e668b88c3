"""Fuzz and load benchmark of issue 12, bounded and on loopback only.

1. **Corpus.** Every hand-made hostile case (``tests/hostile_inputs.py``: the issue's
   cases and relatives) plus ``--mutations`` seeded mutations of the shipped samples,
   each loaded in the app's killable worker (``cilia_core.isolated``), then, when it
   loads, fitted (L = 10) to check fit's own input checks. Classes: clean error,
   accepted, crash (another exception, or a message over 300 characters), hang (over
   the time limit), memory (killed by the worker's memory limit).
2. **30 sessions.** ``python -m app`` on a free 127.0.0.1 port; 30 websocket sessions
   open at once, with ``GET /`` timed meanwhile.
3. **Upload while others refit.** Five tabs keep refitting while a sixth uploads: a
   slow upload (parts trickled over seconds), a 100 MB upload (refused at its start),
   a client that declares 20 MB but sends more (cut off while streaming), the 7.9 MB
   million-column file (refused by the loader) and a 9 MB table just under the caps
   (loaded). The other tabs' websocket ping and the server's RSS are measured.

    .venv/bin/python benchmarks/bench_robustness.py [--mutations 150] [--quick]
"""

from __future__ import annotations

import argparse
import collections
import math
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
import uuid
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "benchmarks")]

import hostile_inputs as hi  # noqa: E402
from bench_app_load import Session, free_port, pct, stop_server, wait_until_serving  # noqa: E402
from viser import _messages  # noqa: E402

from cilia_core.errors import CiliaInputError  # noqa: E402
from cilia_core.formats import MAX_MESSAGE  # noqa: E402
from cilia_core.isolated import measure_load  # noqa: E402

LOAD_TIMEOUT_S = 20.0
PART = 512 * 1024


# ------------------------------------------------------------------ 1. corpus
def run_corpus(n_mutations: int) -> None:
    from cilia_core.pipeline import fit

    root = Path(tempfile.mkdtemp(prefix="cilia-bench-corpus-"))
    cases = hi.crafted(root / "crafted") + hi.mutated(root / "mutated", count=n_mutations)
    counts: dict[str, collections.Counter] = {"crafted": collections.Counter(), "mutated": collections.Counter()}
    fits: collections.Counter = collections.Counter()
    worst: list[tuple[float, str, float, float]] = []
    slowest: list[tuple[float, str]] = []
    longest_msg = 0
    t_all = time.perf_counter()
    for case in cases:
        group = "mutated" if case.name.startswith("mut") else "crafted"
        r = measure_load(case.path, timeout=LOAD_TIMEOUT_S, **case.options)
        kind = {"ok": "accepted", "error": "clean error", "timeout": "hang", "memory": "memory"}.get(r.outcome, "crash")
        if kind == "clean error" and len(r.message) > MAX_MESSAGE:
            kind = "crash"
        if kind == "clean error":
            longest_msg = max(longest_msg, len(r.message))
        if kind in ("crash", "hang", "memory"):
            print(f"  {kind}: {case.name}: {r.message[:200]}")
        counts[group][kind] += 1
        size = case.path.stat().st_size / 1e6 if case.path.is_file() and not case.path.is_symlink() else 0.0
        if r.peak_extra_mb is not None:
            worst.append((r.peak_extra_mb, case.name, size, r.seconds))
        slowest.append((r.seconds, case.name))
        if r.trace is not None:
            if r.trace.n_frames > 5000 or r.trace.n_rods > 200:
                fits["not fitted (over 5000 frames or 200 rods)"] += 1
                continue
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    fit(r.trace, n_intervals=10)
                fits["fitted"] += 1
            except CiliaInputError as exc:
                fits["refused by fit (CiliaInputError)" if len(str(exc)) <= 400 else "crash"] += 1
            except Exception as exc:  # reported as a crash
                fits["crash"] += 1
                print(f"  fit crash: {case.name}: {type(exc).__name__}: {exc}"[:200])
    wall = time.perf_counter() - t_all
    kinds = ["clean error", "accepted", "crash", "hang", "memory"]
    print(f"\n### Corpus: {len(cases)} inputs in {wall:.0f} s (worker time limit {LOAD_TIMEOUT_S:g} s)\n")
    print("| inputs | " + " | ".join(kinds) + " |")
    print("|---|" + "---|" * len(kinds))
    for group, c in counts.items():
        print(f"| {group} ({sum(c.values())}) | " + " | ".join(str(c[k]) for k in kinds) + " |")
    total = counts["crafted"] + counts["mutated"]
    print(f"| **all ({sum(total.values())})** | " + " | ".join(f"**{total[k]}**" for k in kinds) + " |")
    print(f"\nAccepted traces, then fitted (L = 10): {dict(fits)}")
    print(f"Longest error message: {longest_msg} characters")
    print("\nLargest worker memory (peak RSS above the worker's start) and time:\n")
    print("| case | file MB | peak extra MB | seconds |")
    print("|---|---|---|---|")
    for mb, name, size, sec in sorted(worst, reverse=True)[:6]:
        print(f"| {name} | {size:.2f} | {mb:.0f} | {sec:.2f} |")
    print(f"\nSlowest loads: {', '.join(f'{n} {s:.1f} s' for s, n in sorted(slowest, reverse=True)[:4])}")


# ------------------------------------------------------------------ 2./3. server
def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return math.nan


class UploadTab(Session):
    """A tab that also knows its upload button and collects notifications."""

    def __init__(self, port: int) -> None:
        self.upload_uuid: str | None = None
        self.notes: list[tuple[str, str]] = []
        super().__init__(port)

    def _handle(self, m: dict) -> None:
        kind = m.get("type")
        if kind == "GuiUploadButtonMessage":
            with self.changed:
                self.upload_uuid = m["uuid"]
                self.changed.notify_all()
        elif kind in ("NotificationShowMessage", "NotificationUpdateMessage"):
            with self.changed:
                self.notes.append((m["props"]["title"], m["props"]["body"]))
                self.changed.notify_all()
        else:
            super()._handle(m)

    def upload(self, name: str, data: bytes, *, declared: int | None = None, pause: float = 0.0,
               parts: int | None = None) -> None:
        size = len(data) if declared is None else declared
        chunks = [data[i : i + PART] for i in range(0, len(data), PART)] or [b""]
        tid = uuid.uuid4().hex
        self._send(_messages.FileTransferStartUpload(
            source_component_uuid=self.upload_uuid, transfer_uuid=tid, filename=name, mime_type="text/csv",
            part_count=parts if parts is not None else max(len(chunks), math.ceil(size / PART)), size_bytes=size))
        for i, c in enumerate(chunks):
            self._send(_messages.FileTransferPart(source_component_uuid=self.upload_uuid, transfer_uuid=tid,
                                                  part_index=i, content=c))
            if pause:
                time.sleep(pause)


def run_server_checks(n_sessions: int, n_refitting: int) -> None:
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen([sys.executable, "-m", "app", "--host", "127.0.0.1", "--port", str(port)],
                              cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sessions: list[UploadTab] = []
    try:
        wait_until_serving(url, server)
        rss0 = rss_mb(server.pid)
        # --- 2. many sessions at once
        http: list[float] = []
        stop = threading.Event()

        def probe_http() -> None:
            while not stop.is_set():
                t = time.perf_counter()
                urllib.request.urlopen(url, timeout=30).read()
                http.append(time.perf_counter() - t)
                stop.wait(0.05)

        prober = threading.Thread(target=probe_http, daemon=True)
        prober.start()
        t0 = time.perf_counter()
        sessions = [UploadTab(port) for _ in range(n_sessions)]
        for s in sessions:
            if not s.ready(300):
                raise TimeoutError("a session never showed its first fit")
        t_open = time.perf_counter() - t0
        stop.set()
        prober.join(10)
        print(f"\n### {n_sessions} sessions\n")
        print(f"{n_sessions} websocket sessions open, each with its first fit shown, in {t_open:.2f} s; "
              f"GET / meanwhile p50 {1e3 * pct(http, 0.5):.0f} ms, max {1e3 * max(http):.0f} ms "
              f"({len(http)} requests); server RSS {rss0:.0f} → {rss_mb(server.pid):.0f} MB")

        # --- 3. upload while others refit
        uploader, refitters, watcher = sessions[0], sessions[1 : 1 + n_refitting], sessions[-1]
        assert uploader.wait_for(lambda: uploader.upload_uuid is not None, 30)
        busy = threading.Event()
        errors: list[BaseException] = []

        def keep_refitting(k: int, s: UploadTab) -> None:
            r = 0
            try:
                while not busy.is_set():
                    s.refit(10 + (k * 7 + r) % 60, 300)
                    r += 1
            except BaseException as exc:  # reported below
                errors.append(exc)

        def measure(label: str, action) -> None:
            pings: list[float] = []
            done = threading.Event()

            def pinger() -> None:
                while not done.is_set():
                    watcher.ping()
                    done.wait(0.1)
                pings.extend(watcher.pings)

            watcher.pings = []
            n0 = len(uploader.notes)
            before = rss_mb(server.pid)
            th = threading.Thread(target=pinger, daemon=True)
            th.start()
            t = time.perf_counter()
            action()
            uploader.wait_for(lambda: len(uploader.notes) > n0, 120)
            took = time.perf_counter() - t
            time.sleep(1.0)
            done.set()
            th.join(10)
            note = uploader.notes[-1][0] if len(uploader.notes) > n0 else "(no notification)"
            print(f"| {label} | {took:.2f} | {note} | {1e3 * pct(pings, 0.5):.0f} | "
                  f"{1e3 * max(pings, default=math.nan):.0f} | {before:.0f} → {rss_mb(server.pid):.0f} |")

        workers = [threading.Thread(target=keep_refitting, args=(k, s), daemon=True) for k, s in enumerate(refitters)]
        for w in workers:
            w.start()
        time.sleep(2.0)
        print(f"\n### Upload in one tab while {n_refitting} others refit (pings of a further tab)\n")
        print("| upload | seconds to verdict | notification | other tab's ping p50 ms | max ms | server RSS MB |")
        print("|---|---|---|---|---|---|")
        base: list[float] = []
        watcher.pings = []
        for _ in range(20):
            watcher.ping()
            time.sleep(0.1)
        base = list(watcher.pings)
        print(f"| (none: refits only) | – | – | {1e3 * pct(base, 0.5):.0f} | {1e3 * max(base):.0f} | "
              f"{rss_mb(server.pid):.0f} |")
        root = Path(tempfile.mkdtemp(prefix="cilia-bench-up-"))
        corpus = {c.name: c for c in hi.crafted(root)}
        bad = hi.ANGLES.read_bytes().replace(b"phi_3", b"phi_2", 1)
        measure("slow: 2.5 MB in 5 parts, 1 s apart (loader refuses)", lambda: uploader.upload(
            "slow.csv", bad + b"0" * (2_500_000 - len(bad)), pause=1.0))
        measure("100 MB declared (refused at its start)", lambda: uploader.upload(
            "huge.csv", b"", declared=100 * 1024 * 1024))
        measure("declares 20 MB, sends 40 MB (cut off at 20 MB)", lambda: uploader.upload(
            "liar.csv", b"7" * (40 * 1024 * 1024), declared=20 * 1024 * 1024))
        measure("7.9 MB, 1,000,000 columns (loader refuses)", lambda: uploader.upload(
            "wide.csv", corpus["million_columns"].path.read_bytes()))
        measure("9 MB, 999 angle columns × 1500 rows (loads)", lambda: uploader.upload(
            "near_limits_wide.csv", corpus["near_limits_wide"].path.read_bytes()))
        busy.set()
        for w in workers:
            w.join(300)
        if errors:
            raise errors[0]
        print(f"\nServer RSS at the end: {rss_mb(server.pid):.0f} MB (start {rss0:.0f} MB)")
    finally:
        for s in sessions:
            s.close()
        stop_server(server)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mutations", type=int, default=150)
    ap.add_argument("--sessions", type=int, default=30)
    ap.add_argument("--refitting", type=int, default=5)
    ap.add_argument("--skip-corpus", action="store_true")
    ap.add_argument("--skip-server", action="store_true")
    args = ap.parse_args()
    if not args.skip_corpus:
        run_corpus(args.mutations)
    if not args.skip_server:
        run_server_checks(args.sessions, args.refitting)
    return 0


if __name__ == "__main__":
    sys.exit(main())
