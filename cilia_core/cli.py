"""The ``cilia`` command: fit, diagnose and serve from the shell.

Every user-fixable problem (file, parameter) is printed as one line naming it, with
exit status 2, never a traceback. A fit that ran but has problems (``ok`` false: see
:mod:`cilia_core.problems`) prints them in a "problems:" block and exits with status 1;
an ok fit exits 0. Loader warnings are printed in full as ``warning: FILE: …`` lines on
stderr.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from .errors import CiliaInputError, CiliaSolverError

_DEFAULTS = {"damping": 5000.0, "stiffness_max": float("inf")}
_INTERVALS_HELP = "number of control intervals L (default: 50, capped at the frames per beat)"


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("cilia-beat-lab")
    except PackageNotFoundError:  # run from a source tree without installing
        return "unknown (not installed)"


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def _port(text: str) -> int:
    """A TCP port, 0 (any free one) to 65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0-65535, got {port}")
    return port


def _add_trace_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("trace", help="trace file (long CSV, Poon 4-column, angle table) or ImageJ folder/zip")
    p.add_argument("--rods", "-N", type=int, default=None,
                   help="number of rods N (default: the trace's own; 20 for polylines)")
    p.add_argument("--period", type=_number, default=None,
                   help="beat period in seconds (default: estimated by autocorrelation)")
    p.add_argument("--wall-angle", type=_number, default=None,
                   help="direction of the cell surface in radians (default: estimated)")
    _add_load_options(p)
    p.add_argument("--damping", "-b", type=_number, default=_DEFAULTS["damping"],
                   help="damping b (default: %(default)g)")
    p.add_argument("--json", type=Path, default=None, help="write the full result as JSON here")


def _add_load_options(p: argparse.ArgumentParser) -> None:
    """How a file's frames, pixels and odd lengths are read, shared by every command on files."""
    p.add_argument("--fps", type=_number, default=None,
                   help="frames per second, where the file has frames (default: from the file)")
    p.add_argument("--time-unit", choices=["s", "ms", "frames"], default=None,
                   help="what the file's time column holds; frames are divided by --fps "
                   "(default: whole numbers are frames, anything else seconds)")
    p.add_argument("--pixel-size", type=_number, default=None,
                   help="µm per pixel, where the file has pixels (default: units as in the file)")
    p.add_argument("--length-policy", choices=["scale", "truncate"], default="scale",
                   help="what to do with frames whose traced length is off (default: %(default)s)")


def _add_fit_options(p: argparse.ArgumentParser) -> None:
    """The options of the fit itself, shared by ``fit`` and ``batch``."""
    p.add_argument("--intervals", "-L", type=int, default=None, help=_INTERVALS_HELP)
    p.add_argument("--stiffness-max", "-C", type=_number, default=_DEFAULTS["stiffness_max"],
                   help="upper bound C on the stiffness (default: %(default)s, i.e. it does not bind)")
    p.add_argument("--smoothing", type=_number, default=None,
                   help="spline smoothing strength λ (default: chosen by GCV)")
    p.add_argument("--control", default="free",
                   help="control law: free (paper eqs. 6-8) or smooth (default: %(default)s)")
    p.add_argument("--effects", default="", help="comma-separated extra effects, e.g. fluid_drag (default: none)")
    p.add_argument("--harmonics", type=int, default=None, help="harmonics M of the smooth law (default: 2)")
    p.add_argument("--c-harmonics", type=int, default=0, metavar="M_C",
                   help="with --control smooth: each stiffness c_i(t) varies with M_C harmonics of "
                   "its own, kept in [0, C] (no --effects; default: constant c)")
    p.add_argument("--functional", choices=["weak", "strong"], default="weak",
                   help="least-squares criterion of the free law: weak form (needs φ, φ') or pointwise "
                   "forces (needs φ'') (default: %(default)s)")
    p.add_argument("--no-verify", action="store_true", help="skip the forward simulation")


def _fit_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """``fit``'s keywords from the shared fit options (defaults left to ``fit``)."""
    kw: dict[str, Any] = {
        "n_intervals": args.intervals, "stiffness_max": args.stiffness_max,
        "smoothing": args.smoothing, "control": args.control, "verify": not args.no_verify,
        "functional": args.functional,
    }
    effects = _effects(args.effects)
    if effects:
        kw["effects"] = effects
    if args.harmonics is not None:
        if args.control == "free":  # fit would ignore it: say so rather than fit another model
            raise CiliaInputError("--harmonics is the smooth law's M; the free law has intervals "
                                  "(-L): add --control smooth, or drop --harmonics")
        kw["n_harmonics"] = args.harmonics
    if args.c_harmonics:
        kw["c_harmonics"] = args.c_harmonics
    return kw


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="cilia",
        description="Cilia Beat Lab: identify a hinged-rod model of a beating cilium "
        "(Krivovichev & Tregoubov 2011) by inverse dynamics, and verify it.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = ap.add_subparsers(dest="command", required=True)

    f = sub.add_parser("fit", help="fit c(t) and ψ⁰(t) and verify by forward simulation",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_trace_options(f)
    _add_fit_options(f)
    f.add_argument("--fourier", type=Path, default=None, metavar="DIR",
                   help="write the smoothed beat as Fourier coefficient tables (Poon et al. "
                   "layout: beat_{x,y}_{cos,sin}_coeffs.dat) into DIR")
    f.add_argument("--fourier-modes", type=int, default=None, metavar="M",
                   help="Fourier modes to keep, m = 0…M-1 (default: the fewest within 1%% "
                   "of the cilium length)")

    d = sub.add_parser("diagnose", help="rank the physical effects the model is missing",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_trace_options(d)
    d.add_argument("--control", choices=["auto", "free", "smooth"], default="auto",
                   help="control law family: auto chooses law and size by the information criterion "
                   "(default: %(default)s)")
    d.add_argument("--law-size", type=int, default=None,
                   help="fix the law's size: L intervals (free) or M harmonics (smooth) (default: chosen)")
    d.add_argument("--c-harmonics", type=int, default=0, metavar="M_C",
                   help="add smooth M=4 with each stiffness c_i(t) varying by M_C harmonics of its own "
                   "to the ladder; with --control smooth --law-size M, that law with c(t) varying is the "
                   "law (default: %(default)s, constant stiffness)")
    d.add_argument("--effects", default="", help="effects already included, comma-separated (default: none)")
    d.add_argument("--min-delta-ic", type=_number, default=10.0,
                   help="information-criterion drop an effect needs to be significant (default: %(default)g)")
    d.add_argument("--min-gain", type=_number, default=0.25,
                   help="least share of the held-out error an effect must remove to be significant "
                   "(default: %(default)g)")
    d.add_argument("--refine", type=int, nargs="?", const=None, default=0, metavar="RUNS",
                   help="refine every control by output error on the training beats' raw angles "
                   "(at most RUNS training runs each; without a number 60 for lm, 4 for chord) "
                   "before it predicts the held-out beat: more power on noisy beats, several "
                   "times slower (default: off)")
    # trajectory.REFINE_METHODS, written out: importing it here would add scipy.optimize to
    # every command's start (0.25 s)
    d.add_argument("--refine-method", choices=("lm", "chord"), default="lm",
                   help="lm: Levenberg–Marquardt until converged; chord: three steps at a fixed "
                   "damping, several times faster, with --control smooth only (default: %(default)s)")
    d.add_argument("--fast", action="store_true",
                   help="skip the calibration (no null beats, no p-values): quicker, and the verdicts "
                   "are uncalibrated")
    d.add_argument("--alpha", type=_number, default=0.01,
                   help="family-wise error rate of the calibrated test, Holm over the effects tried "
                   "(default: %(default)g)")
    d.add_argument("--null-beats", type=int, default=100,
                   help="at most this many null replicates per screened effect for its p-value; "
                        "each stops once more could not change its verdict (default: %(default)d)")
    d.add_argument("--all-null-beats", action="store_true",
                   help="draw all --null-beats for every screened effect, with no early stop: the "
                        "full run's p-values, slower")
    d.add_argument("--seed", type=int, default=0, help="seed of the null replicates' noise")
    d.add_argument("--calibration-budget", type=_number, default=1800.0,
                   help="seconds the null replicates may take; an effect left incomplete is not judged "
                   "significant (default: %(default)g)")
    d.add_argument("--coefficient-draws", type=int, default=20, metavar="N",
                   help="noise draws of the fitted model behind each significant effect's coefficient ± "
                   "(a parametric bootstrap of its θ search; calibrated runs; 0: the search's own "
                   "Gauss-Newton ±, which understates it) (default: %(default)d)")
    d.add_argument("--detectability", action="store_true",
                   help="also estimate, by simulation, the size of each effect this diagnosis would find in "
                   "this trace with 80%% power: what a 'not significant' could and could not have "
                   "found (minutes more)")
    d.add_argument("--detect-draws", type=int, default=8,
                   help="noise draws per effect size simulated for the detectability (default: %(default)d)")
    d.add_argument("--marginal", action="store_true",
                   help="judge each effect alone against the law; by default every other significant "
                   "effect is judged again with the best one in the model, and one it explains "
                   "is not significant (explained by it)")
    d.add_argument("--jobs", type=int, default=None,
                   help="worker processes for the candidates (default: every core)")
    # trajectory.FUNCTIONALS, written out for the same reason
    d.add_argument("--functional", choices=("weak", "strong", "per-family"), default="weak",
                   help="criterion of the control identification: weak, strong (pointwise), or "
                   "per-family (the smooth laws pointwise, the free laws weak; with --c-harmonics 1 "
                   "it found smooth- and varying-law damping the default misses, README) "
                   "(default: %(default)s)")
    d.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")

    bt = sub.add_parser("batch", help="fit many traces and write one summary table (CSV)",
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    bt.add_argument("traces", nargs="+", help="trace files or ImageJ folders/zips")
    bt.add_argument("--out", type=Path, required=True, help="directory for summary.csv", metavar="DIR")
    bt.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="Dask scheduler address, e.g. tcp://host:8786 (default: fit in this process)")
    bt.add_argument("--rods", "-N", type=int, default=None,
                    help="number of rods N (default: each trace's own; 20 for polylines)")
    _add_load_options(bt)
    bt.add_argument("--damping", "-b", type=_number, default=_DEFAULTS["damping"],
                    help="damping b (default: %(default)g)")
    _add_fit_options(bt)

    s = sub.add_parser("serve", help="start the browser app",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("trace", nargs="?", default=None, help="trace to open (default: the shipped sample beat)")
    s.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default: %(default)s); anything but loopback is public")
    s.add_argument("--port", type=_port, default=8080, help="port (default: %(default)s; 0: any free port)")
    s.add_argument("--rods", "-N", type=int, default=None, help="starting number of rods (default: the trace's)")
    s.add_argument("--intervals", "-L", type=int, default=None,
                   help="starting number of intervals (default: 50, capped at the frames per beat)")
    return ap


def _load(args: argparse.Namespace):
    """Load the trace; its warnings go to stderr in full, one clean line each."""
    from .errors import CiliaWarning
    from .formats import load_trace

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CiliaWarning)  # printed below, all of them
        trace = load_trace(
            args.trace, n_rods=args.rods, fps=args.fps, pixel_size=args.pixel_size,
            wall_angle=args.wall_angle, length_policy=args.length_policy, period=args.period,
            time_unit=args.time_unit,
        )
    for msg in trace.warnings:
        print(f"warning: {msg}", file=sys.stderr)
    return trace


def _refine_runs(args: argparse.Namespace) -> int:
    """--refine's runs: as given, or (no number) the method's usual count."""
    if args.refine is not None:
        return args.refine
    from .trajectory import CHORD_RUNS, REFINE_RUNS

    return CHORD_RUNS if args.refine_method == "chord" else REFINE_RUNS


def _effects(text: str) -> tuple[str, ...]:
    return tuple(e.strip() for e in text.split(",") if e.strip())


def _fmt(x: float) -> str:
    """A K value in a fixed width of 9 ("-" when not verified, so columns stay aligned)."""
    return f"{x:.3e}" if np.isfinite(x) else f"{'-' if np.isnan(x) else x:>9}"


def _cmd_fit(args: argparse.Namespace) -> int:
    from .pipeline import fit

    trace = _load(args)
    res = fit(trace, n_rods=args.rods, damping=args.damping, period=args.period, **_fit_kwargs(args))
    out = res.to_json()
    n = res.n_rods
    unit = "frames (units assumed: no fps)" if res.time_unit == "frames" else "s"
    print(f"{trace.source}: {trace.n_frames} frames, period {res.period:.6g} {unit}, "
          f"N = {n}, L = {res.n_intervals}, b = {args.damping:g}, C = {args.stiffness_max:g}")
    for note in res.notes:
        print(f"note: {note}")
    print(f"force residual (relative RMS): {res.residual_rms_rel:.4f} "
          f"(of the control force Q^rel + bψ': {res.residual_rms_control:.4f})")
    print("K_mean = - (not verified: --no-verify)" if args.no_verify
          else f"K_mean = {_fmt(res.K_mean).strip()}")
    print("  rod        K_i      c_min      c_max")
    for i in range(n):
        print(f"  {i + 1:3d}  {_fmt(res.K[i])}  {res.c[:, i].min():9.4g}  {res.c[:, i].max():9.4g}")
    for name, coefs in out.get("effects", {}).items():
        print(f"  effect {name}: " + ", ".join(f"{k} = {v:.4g}" for k, v in coefs.items()))
    print("timings (s): " + ", ".join(f"{k} {v:.4f}" for k, v in res.timings.items()))
    if args.fourier is not None:
        from .fourier import fourier_beat

        fb = fourier_beat(res, n_modes=args.fourier_modes)
        paths = fb.write(args.fourier, prefix=Path(trace.source).stem or "beat")
        print(f"wrote {fb.n_modes} Fourier modes (RMS error {fb.rms_error:.3g} cilium lengths) "
              f"to {args.fourier}: " + ", ".join(p.name for p in paths))
        out["fourier"] = {"dir": str(args.fourier), "n_modes": fb.n_modes,
                          "rms_error": fb.rms_error, "files": [str(p) for p in paths]}
    from .problems import problems_text

    print(problems_text(res.problems))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
        print(f"wrote {args.json}")
    return 0 if res.ok else 1


def _cmd_diagnose(args: argparse.Namespace) -> int:
    from .diagnose import diagnose

    trace = _load(args)
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=100, desc="diagnosis", unit="%", file=sys.stderr, leave=False,
                   bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining} {postfix}")

    def progress(frac: float, text: str) -> None:
        if bar is not None:
            bar.update(int(round(100 * frac)) - bar.n)
            bar.set_postfix_str(text, refresh=True)

    try:
        dg = diagnose(trace, n_rods=args.rods, damping=args.damping, control=args.control,
                      law_size=args.law_size, law_c_harmonics=args.c_harmonics,
                      effects=_effects(args.effects),
                      min_delta_ic=args.min_delta_ic, min_gain=args.min_gain, n_jobs=args.jobs,
                      functional=args.functional, refine=_refine_runs(args), refine_method=args.refine_method,
                      calibrate=not args.fast, n_null=args.null_beats,
                      stop_early=not args.all_null_beats,
                      alpha=args.alpha, seed=args.seed, calibration_budget=args.calibration_budget,
                      detect=args.detectability, detect_replicates=args.detect_draws,
                      n_boot=args.coefficient_draws, stepwise=not args.marginal, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    out = dg.to_json()
    print(f"{trace.source}: {trace.n_frames} frames")
    print(dg.summary())
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
        print(f"wrote {args.json}")
    return 0 if dg.ok else 1


def _cmd_batch(args: argparse.Namespace) -> int:
    from .batch import SUMMARY_NAME, run_batch

    rows = run_batch(args.traces, out_dir=args.out, scheduler=args.scheduler, n_rods=args.rods,
                     damping=args.damping, fps=args.fps, time_unit=args.time_unit,
                     pixel_size=args.pixel_size, length_policy=args.length_policy,
                     **_fit_kwargs(args))
    failed = [r for r in rows if not r.ok]
    flagged = [r for r in rows if r.ok and r.problems]
    print(f"{len(rows) - len(failed)} of {len(rows)} traces fitted ({len(flagged)} with problems); "
          f"wrote {args.out / SUMMARY_NAME}")
    for r in failed:
        print(f"  {r.error}" if r.error.startswith(r.trace) else f"  {r.trace}: {r.error}")
    for r in flagged:
        print(f"  {r.trace}: problems: {r.problems}")
    warned = [r for r in rows if r.load_warnings]
    for r in warned:
        first, *rest = r.load_warnings.split(" | ")
        print(f"  {r.trace}: {1 + len(rest)} loader warning{'s' * bool(rest)} (first: {first}); "
              "all in the load_warnings column")
    return 1 if failed or flagged else 0


def _cmd_serve(args: argparse.Namespace) -> int:
    # The one import of the app from the numerics package, here and lazily: cilia_core
    # never imports app at module level (``python -m app`` comes back through this parser).
    from app import serve

    from ._kernels import warm_up

    _check_port(args.host, args.port)
    if not _kernels_cached():
        print("cilia: preparing compiled kernels (about 15 s, first run only)…", flush=True)
    warm_up()

    serve(args.trace, host=args.host, port=args.port, n_rods=args.rods, n_intervals=args.intervals)
    return 0


def _kernels_cached() -> bool:
    """True when numba's on-disk cache already holds the compiled kernels."""
    import os

    from . import _kernels

    if not _kernels.HAVE_NUMBA:
        return True
    dirs = [Path(_kernels.__file__).parent / "__pycache__"]
    if os.environ.get("NUMBA_CACHE_DIR"):
        dirs.append(Path(os.environ["NUMBA_CACHE_DIR"]))
    return any(any(d.rglob("_kernels.*.nbi")) for d in dirs if d.is_dir())


def _check_port(host: str, port: int) -> None:
    """A busy port is an error naming it, not a silent move to the next one."""
    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is not busy
        try:
            sock.bind((host, port))
        except OSError as exc:
            raise CiliaInputError(
                f"port {port} on {host} is in use or not available ({exc.strerror}); "
                "stop the other server or pass another --port (0: any free port)"
            ) from None


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``cilia`` console script."""
    args = _parser().parse_args(argv)
    try:
        if args.command == "fit":
            return _cmd_fit(args)
        if args.command == "diagnose":
            return _cmd_diagnose(args)
        if args.command == "batch":
            return _cmd_batch(args)
        return _cmd_serve(args)
    except CiliaInputError as exc:
        print(f"cilia: error: {exc}", file=sys.stderr)
        return 2
    except CiliaSolverError as exc:  # the input was fine, but a solve failed: say which
        print(f"cilia: solver failed: {exc}", file=sys.stderr)
        return 1
    except (FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        print(f"cilia: error: {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # e.g. `cilia fit … | head`: the reader left, nothing to report
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def run() -> None:
    """The ``cilia`` console script: :func:`main` in a process of its own.

    The process's objects are frozen out of the garbage collector once the package is
    imported, and again before the exit. numba and llvmlite leave a large graph of
    objects that lives until the end anyway; without the freeze, every full collection
    during the command and the interpreter's last one at shutdown walk it again (on a
    cold ``cilia fit`` 0.16 s of 1.04 s, measured by ``benchmarks/bench_refit.py``).
    Only the console script does this: :func:`main` called in a running process leaves
    that process's collector alone.
    """
    import gc

    gc.freeze()
    code = main()
    gc.freeze()
    sys.exit(code)


if __name__ == "__main__":
    run()
