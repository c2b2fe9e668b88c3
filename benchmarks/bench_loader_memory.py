"""Peak memory and time of the loader on the costliest hostile files (issue 12's bound).

Each file is loaded in the app's killable worker (``cilia_core.isolated.measure_load``,
the same measurement as ``bench_robustness.py``: the worker's peak RSS above its start).
The worker is forked from a fork server that has already imported the loader and pandas,
so the peak is what the *file* costs, not the import. ``--cold-pandas`` measures as before
the fork server preloaded pandas (its import, about 32 MB, then counts against every load).

    .venv/bin/python benchmarks/bench_loader_memory.py [--cold-pandas] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import io
import multiprocessing
import sys
import tempfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import hostile_inputs as hi  # noqa: E402

from cilia_core import isolated  # noqa: E402

#: The crafted cases that cost the most (``tests/hostile_inputs.py``).
CRAFTED = ["near_limits_wide", "near_limits_long", "million_columns", "long_line", "many_lines",
           "many_frames", "many_points_one_frame", "zip_bomb", "zip_many_members", "form_feeds"]


def extra_cases(root: Path) -> list[hi.Case]:
    """Further worst cases: the same sizes through the other layouts and the error paths."""
    root.mkdir(parents=True, exist_ok=True)
    cases = []

    def add(name: str, data: bytes, suffix: str = ".csv", **options) -> None:
        p = root / f"{name}{suffix}"
        p.write_bytes(data)
        cases.append(hi.Case(name, p, options))

    wide = hi.near_limits_wide_text().encode()
    add("wide_bad_last_cell", wide[: wide.rstrip().rfind(b",") + 1] + b"abc\n")
    long = hi.near_limits_long_text()
    add("poon_near_limits", "".join(
        f"{p} {p * 0.1 + 1e-4 * (f % 40):.4f} {p * 0.5:.4f} {f}\n" for f in range(19_990) for p in range(10)
    ).encode(), fps=100.0)
    body = long.split("\n", 1)[1].splitlines()
    add("long_with_comments", ("time,point,x,y\n" + "".join(f"# c\n{r}\n" for r in body[:99_990])).encode())
    add("long_tab_separated", long.replace(",", "\t").encode())
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for k in range(5_000):  # the ImageJ cap (49,990 frames took 59 s before it)
            zf.writestr(f"f{k}.txt", f"0\t0\n1\t{1 + (k % 40) * 1e-3:.3f}\n2\t2\n")
    add("zip_5000_frames", buf.getvalue(), ".zip", fps=100.0)
    return cases


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cold-pandas", action="store_true", help="fork server without pandas preloaded (as before)")
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--timeout", type=float, default=60.0)
    args = ap.parse_args()
    if args.cold_pandas:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["cilia_core.formats", "cilia_core.isolated"])
        isolated._ctx = ctx
    root = Path(tempfile.mkdtemp(prefix="cilia-bench-mem-"))
    crafted = {c.name: c for c in hi.crafted(root / "crafted")}
    cases = [crafted[n] for n in CRAFTED] + extra_cases(root / "extra")
    if args.only:
        cases = [c for c in cases if c.name in args.only]
    isolated.measure_load(hi.ANGLES)  # start the fork server outside the timings
    print(f"fork server preloads pandas: {not args.cold_pandas and 'pandas' in isolated.PRELOAD}\n")
    print("| case | file MB | outcome | peak extra MB | × file | seconds |")
    print("|---|---|---|---|---|---|")
    for case in cases:
        size = case.path.stat().st_size / 1e6
        r = isolated.measure_load(case.path, timeout=args.timeout, **case.options)
        mb = r.peak_extra_mb
        ratio = "–" if mb is None else f"{mb / size:.1f}"
        shown = "–" if mb is None else f"{mb:.0f}"
        what = r.outcome if r.outcome != "error" else f"error: {r.message[len(str(case.path)):][:60]}"
        print(f"| {case.name} | {size:.2f} | {what} | {shown} | {ratio} | {r.seconds:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
