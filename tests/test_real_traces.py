"""Issue 11: hand-trace-quality traces, honest results (ok / problems), units, Fourier export."""

from __future__ import annotations

import json
import socket
import warnings
from pathlib import Path

import numpy as np
import pytest

from cilia_core import fit, load_trace, make_trace
from cilia_core.cli import main
from cilia_core.fourier import FourierBeat, fourier_beat, smoothed_positions
from cilia_core.handtrace import hand_trace, tangent_angle
from cilia_core.period import estimate_period, tip_period
from cilia_core.problems import KINDS, Problem
from cilia_core.smoothing import phase_clusters
from cilia_core.synthetic import base_model_beat

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_data" / "ciliary_beat.csv"


def _load(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_trace(path, **kw)


def _hand_csv(factory, name: str, **kw) -> Path:
    p = factory.mktemp(name) / f"{name}.csv"
    hand_trace(frames_per_beat=13, **kw).write(p)
    return p


@pytest.fixture(scope="module")
def short_csv(tmp_path_factory) -> Path:
    """17 frames at 13 per beat, 1° tracing noise, ±30% lengths, time column stepping by 4."""
    return _hand_csv(tmp_path_factory, "short", n_frames=17, noise_deg=1.0,
                     length_range=(0.7, 1.3), seed=1)


@pytest.fixture(scope="module")
def hook_csv(tmp_path_factory) -> Path:
    """A hook: the tip turns up to 3.6 rad (> π) from the base; 33 frames, 0.6-1.35× lengths."""
    return _hand_csv(tmp_path_factory, "hook", n_frames=33, curl=3.6,
                     length_range=(0.6, 1.35), seed=3)


def test_short_trace_period_agrees_with_tip_autocorrelation(short_csv):
    tr = _load(short_csv, time_unit="ms")
    est = estimate_period(tr.time, tr.phi)
    tip = tip_period(tr.time, tr.phi)
    assert tip is not None and est.method != "span"
    assert est.period == pytest.approx(0.052, rel=0.02)  # 13 frames × 4 ms
    assert abs(est.period - tip) <= 0.1 * tip
    res = fit(tr)
    assert res.n_intervals == 13 and any("capped" in n for n in res.notes)
    assert res.ok, res.problems
    assert "period_fallback" not in {p.kind for p in res.problems}


def test_too_short_trace_is_flagged_as_fallback():
    """Under 1.2 beats no autocorrelation has a peak: the period is the span, and flagged."""
    ht = hand_trace(n_frames=14, frames_per_beat=13, seed=2)
    phases = ht.frame_phase
    phi = tangent_angle((np.arange(20) + 0.5) / 20, phases)
    res = fit(make_trace(phases * 0.052, phi), verify=False)
    kinds = {p.kind for p in res.problems}
    assert res.params["period_method"] == "span"
    assert "period_fallback" in kinds and "verification_not_run" in kinds and not res.ok
    assert not res.verified


def test_hook_shaped_beat_fits(hook_csv):
    """The tip curls past the base direction; the fit explained nothing (relative residual
    0.99 at every L) because one spline knot per raw distinct phase left empty knot
    intervals once the period was not a whole number of frames."""
    s = np.linspace(0, 1, 50)
    turn = tangent_angle(s, np.linspace(0, 1, 200), curl=3.6)
    assert np.max(turn[:, -1] - turn[:, 0]) > np.pi  # a real hook
    tr = _load(hook_csv, time_unit="ms")
    ratio = np.array(tr.meta["frame_length_ratio"])
    assert ratio.min() < 0.8 and ratio.max() > 1.2
    res = fit(tr)
    assert res.residual_rms_control < 0.5 and res.K_mean < 0.02
    assert res.ok, res.problems
    assert res.smooth.n_knots == 13


def test_phase_clusters_merge_beats_a_hair_apart():
    phase = np.mod(np.arange(33) / 12.996, 1.0)
    assert np.unique(np.round(phase, 9)).size == 33
    assert phase_clusters(phase) == 13
    assert phase_clusters(np.random.default_rng(0).uniform(0, 1, 200)) > 150


def test_no_fps_is_units_assumed(short_csv, tmp_path):
    tr = _load(short_csv)
    res = fit(tr)
    assert res.time_unit == "frames" and not res.ok
    assert "units_assumed" in {p.kind for p in res.problems}
    js = res.to_json()
    assert js["ok"] is False and js["time_unit"] == "frames" and "period_s" not in js
    assert js["period"] == pytest.approx(52, rel=0.02)
    assert {"kind": "units_assumed"} .items() <= js["problems"][0].items()
    fps = fit(_load(short_csv, time_unit="frames", fps=250.0))
    assert fps.time_unit == "s" and fps.period == pytest.approx(52 / 250, rel=0.02)


def test_fit_that_explains_nothing_is_flagged(tmp_path):
    """Random angles folded on a made-up period: GCV flattens them, nothing is explained."""
    rng = np.random.default_rng(0)
    t = np.arange(60) * 0.001
    phi = np.cumsum(rng.normal(0, 0.05, (60, 8)), axis=1) + rng.normal(0, 0.6, (60, 1))
    res = fit(make_trace(t, phi), period=0.02)
    kinds = {p.kind for p in res.problems}
    assert not res.ok and "residual_high" in kinds and "oversmoothed" in kinds
    src = tmp_path / "noise.csv"
    src.write_text("time," + ",".join(f"phi_{i + 1}" for i in range(8)) + "\n" + "\n".join(
        f"{ti:.4f}," + ",".join(f"{v:.5f}" for v in row) for ti, row in zip(t, phi, strict=True)))
    out = tmp_path / "fit.json"
    assert main(["fit", str(src), "--period", "0.02", "--json", str(out)]) == 1
    js = json.loads(out.read_text())
    assert js["ok"] is False and "residual_high" in {p["kind"] for p in js["problems"]}


def test_truth_and_sample_stay_ok():
    beat = base_model_beat()
    res = fit(beat.trace, n_intervals=10)
    assert res.ok, res.problems  # relative to Q^rel alone its residual is 1.4; K is 3e-6
    assert res.residual_rms_control < 0.3 and res.verified
    sample = fit(_load(SAMPLE))
    assert sample.ok, sample.problems
    assert sample.to_json()["period_s"] == pytest.approx(0.04, rel=1e-3)


def test_problem_kinds_are_documented():
    doc = (ROOT / "docs" / "model.md").read_text()
    readme = (ROOT / "README.md").read_text()
    for kind in KINDS:
        assert f"`{kind}`" in doc and f"`{kind}`" in readme, kind
    assert Problem("x", "y").to_json() == {"kind": "x", "message": "y"}


def test_intervals_above_frames_and_rods_above_segments(short_csv):
    tr = _load(short_csv, time_unit="ms", n_rods=30)
    tr.meta["segments"] = 20  # as a 20-point hand trace would have
    res = fit(tr, n_intervals=50, verify=False)
    kinds = {p.kind for p in res.problems}
    assert {"intervals_above_frames", "rods_above_segments"} <= kinds


def test_fourier_round_trip(tmp_path):
    res = fit(_load(SAMPLE), verify=False)
    fb = fourier_beat(res)
    assert fb.rms_error <= 0.01 and 1 < fb.n_modes <= 12
    paths = fb.write(tmp_path, prefix="sample")
    assert [p.name for p in paths] == [f"sample_{n}_coeffs.dat" for n in
                                       ("x_cos", "x_sin", "y_cos", "y_sin")]
    back = FourierBeat.read(tmp_path, prefix="sample")
    assert back.x_cos.shape == (fb.n_modes, 3)
    theta, pos = smoothed_positions(res)
    n = pos.shape[1] - 1
    s = np.arange(n + 1) / n
    rec = back.positions(s, theta) * fb.mean_length  # undo the unit-mean-length scaling
    err = np.sqrt(np.mean(np.sum((rec - pos) ** 2, axis=-1)))
    assert err < 0.012 and np.allclose(rec[:, 0], 0.0)
    coarse = fourier_beat(res, n_modes=2)
    assert coarse.n_modes == 2 and coarse.rms_error > 3 * fb.rms_error


def test_cli_fit_output(short_csv, tmp_path, capsys):
    assert main(["fit", str(short_csv), "--time-unit", "ms", "--no-verify",
                 "--fourier", str(tmp_path / "f")]) == 1  # not verified is a problem
    out, err = capsys.readouterr()
    assert "period 0.05" in out and " s, N = 20" in out and "nan" not in out
    rows = [ln for ln in out.splitlines() if ln.startswith("    ") and ln.split()[0].isdigit()]
    assert len({len(r) for r in rows[:9]}) == 1  # the rod table stays aligned
    assert "problems:\n  verification_not_run" in out
    assert (tmp_path / "f" / "short_x_cos_coeffs.dat").exists()
    lines = [ln for ln in err.splitlines() if ln]
    assert lines and all(ln.startswith(f"warning: {short_csv}: ") for ln in lines)
    assert "CiliaWarning" not in err and "return _frames_to_trace" not in err
    assert main(["fit", str(short_csv)]) == 1
    out, _ = capsys.readouterr()
    assert "frames (units assumed" in out and "units_assumed" in out


def test_cli_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.startswith("cilia ")


def test_cli_messages_say_what_the_file_is(capsys):
    assert main(["fit", str(ROOT / "README.md")]) == 2
    err = capsys.readouterr().err
    assert "this is text" in err and "decimal comma" not in err
    assert main(["fit", str(ROOT / "sample_data")]) == 2
    err = capsys.readouterr().err
    assert "a whole trace" in err and "cilia batch" in err


def test_serve_refuses_a_busy_port(capsys):
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen(1)
        port = sock.getsockname()[1]
        assert main(["serve", "--port", str(port)]) == 2
    assert f"port {port}" in capsys.readouterr().err


def test_kernel_message_only_when_not_cached(tmp_path, monkeypatch):
    from cilia_core import _kernels
    from cilia_core.cli import _kernels_cached

    _kernels.warm_up()  # fills numba's on-disk cache (or loads it)
    assert _kernels_cached() or not _kernels.HAVE_NUMBA
    monkeypatch.setattr(_kernels, "__file__", str(tmp_path / "_kernels.py"))
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    assert not _kernels_cached() or not _kernels.HAVE_NUMBA
