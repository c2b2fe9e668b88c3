"""Every trace layout in, N rods out; every bad input named; the beat period."""

from __future__ import annotations

import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cilia_core.errors import CiliaInputError, CiliaWarning
from cilia_core.formats import estimate_period, fold_beats, load_trace
from cilia_core.polyline import chain_positions, estimate_wall_angle

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_data" / "ciliary_beat.csv"


def beat(n_frames: int = 30, n_rods: int = 20, fpb: float = 15.0) -> tuple[np.ndarray, np.ndarray]:
    """Times (s) and angles (frames, N) of a smooth asymmetric travelling-bend beat."""
    t = np.arange(n_frames) / 500.0
    th = 2 * np.pi * np.arange(n_frames)[:, None] / fpb
    i = np.arange(n_rods)[None, :] / n_rods
    phi = 0.7 * np.sin(th - 2.0 * i) * (0.5 + i) + 0.25 * np.sin(2 * th - 1.0 * i) - 0.1
    return t, phi


def fmt(v: float) -> str:
    return repr(float(v))


def write_long(path: Path, t, pos, *, header="time,point,x,y", comments=(), time_col=None):
    lines = [*comments, header]
    for k in range(len(t)):
        for j, (x, y) in enumerate(pos[k]):
            tv = t[k] if time_col is None else time_col[k]
            lines.append(f"{fmt(tv)},{j},{fmt(x)},{fmt(y)}")
    path.write_text("\n".join(lines) + "\n")
    return path


def to_image(pos, *, wall=0.0, base=(120.0, 340.0), px=1.0):
    """Wall-frame positions (µm) → image pixels (y down), wall at ``wall`` on screen."""
    c, s = np.cos(wall), np.sin(wall)
    up = pos @ np.array([[c, -s], [s, c]]).T / px
    return np.stack([base[0] + up[..., 0], base[1] - up[..., 1]], axis=-1)


def load_quiet(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CiliaWarning)
        return load_trace(path, **kw)


# --------------------------------------------------------------------------- round trips


def test_long_csv_round_trip(tmp_path):
    t, phi = beat()
    pos = chain_positions(phi) * 0.5  # 10 µm cilium
    path = write_long(tmp_path / "a.csv", t, pos, comments=["# units: um"])
    tr = load_trace(path, n_rods=20, wall_angle=0.0)
    assert np.abs(tr.phi - phi).max() < 1e-6
    np.testing.assert_allclose(tr.time, t)
    assert tr.meta["format"] == "long-csv"
    assert tr.meta["length_um"] == pytest.approx(10.0)
    assert tr.meta["rod_length_um"] == pytest.approx(0.5)
    assert tr.warnings == ()


def test_long_csv_frame_column_fps_and_rotated_wall(tmp_path):
    t, phi = beat()
    wall = 0.35
    c, s = np.cos(wall), np.sin(wall)
    pos = chain_positions(phi) @ np.array([[c, -s], [s, c]]).T + [3.0, -2.0]
    lines = ["frame,point,x,y,comment"]
    for k in range(len(t)):
        for j, (x, y) in enumerate(pos[k]):
            lines.append(f"{k},{j},{fmt(x)},{fmt(y)},ignored")
    path = tmp_path / "frames.csv"
    path.write_text("\n".join(lines))
    tr = load_trace(path, fps=500.0, wall_angle=wall, pixel_size=0.25)
    assert np.abs(tr.phi - phi).max() < 1e-6
    np.testing.assert_allclose(tr.time, t)
    assert tr.meta["fps"] == 500.0 and tr.meta["pixel_size_um"] == 0.25
    assert tr.meta["length_um"] == pytest.approx(20 * 0.25)


def test_frame_numbers_without_fps_warn(tmp_path):
    t, phi = beat()
    pos = chain_positions(phi)
    path = write_long(tmp_path / "f.csv", t, pos, header="frame,point,x,y",
                      time_col=np.arange(len(t)))
    with pytest.warns(CiliaWarning, match="no fps"):
        tr = load_trace(path, wall_angle=0.0)
    assert tr.meta["time_unit"] == "frame"
    np.testing.assert_allclose(tr.time, np.arange(len(t)))


def test_points_in_any_row_order(tmp_path):
    t, phi = beat(10)
    pos = chain_positions(phi)
    rows = [(k, j, x, y) for k in range(10) for j, (x, y) in enumerate(pos[k])]
    rng = np.random.default_rng(0)
    rng.shuffle(rows)
    text = "time,point,x,y\n" + "\n".join(
        f"{fmt(t[k])},{j},{fmt(x)},{fmt(y)}" for k, j, x, y in rows
    )
    (tmp_path / "s.csv").write_text(text)
    tr = load_trace(tmp_path / "s.csv", wall_angle=0.0)
    assert np.abs(tr.phi - phi).max() < 1e-6


def test_poon_four_column_round_trip(tmp_path):
    t, phi = beat()
    img = to_image(chain_positions(phi) * 0.5, px=0.1)  # 5 px per rod
    lines = [
        f"{j + 1},{fmt(x)},{fmt(y)},{k}" for k in range(len(t)) for j, (x, y) in enumerate(img[k])
    ]
    (tmp_path / "poon.csv").write_text("\n".join(lines) + "\n")
    tr = load_trace(tmp_path / "poon.csv", fps=500.0, pixel_size=0.1, wall_angle=0.0)
    assert tr.meta["format"] == "poon-4col"
    assert tr.meta["y_axis"].startswith("down")
    assert np.abs(tr.phi - phi).max() < 1e-6
    np.testing.assert_allclose(tr.time, t)
    assert tr.meta["length_um"] == pytest.approx(10.0)


def test_poon_time_in_seconds(tmp_path):
    t, phi = beat()
    img = to_image(chain_positions(phi))
    lines = [
        f"{j},{fmt(x)},{fmt(y)},{fmt(t[k] + 0.001)}"
        for k in range(len(t)) for j, (x, y) in enumerate(img[k])
    ]
    (tmp_path / "p.csv").write_text("\n".join(lines))
    tr = load_trace(tmp_path / "p.csv", wall_angle=0.0)
    np.testing.assert_allclose(tr.time, t + 0.001)
    assert np.abs(tr.phi - phi).max() < 1e-6


def test_angle_table_round_trip_and_rediscretisation(tmp_path):
    t, phi = beat()
    header = "time," + ",".join(f"phi_{i + 1}" for i in range(phi.shape[1]))
    rows = [",".join(fmt(v) for v in [t[k], *phi[k]]) for k in range(len(t))]
    path = tmp_path / "angles.csv"
    path.write_text("# a comment\n" + header + "\n" + "\n".join(rows))
    tr = load_trace(path)
    assert tr.meta["format"] == "angle-table"
    assert np.abs(tr.phi - phi).max() < 1e-12
    tr10 = load_trace(path, n_rods=10)
    assert tr10.phi.shape == (len(t), 10)
    # Same shape: 10-rod chords join every second joint of the 20-rod chain, and the
    # tips agree to the chord-versus-arc difference (rods of length 2).
    joints = chain_positions(phi)[:, ::2]
    d = np.diff(joints, axis=1)
    np.testing.assert_allclose(tr10.phi, np.arctan2(d[..., 0], d[..., 1]), atol=1e-9)
    tip10 = 2.0 * chain_positions(tr10.phi)[:, -1]
    assert np.abs(tip10 - joints[:, -1]).max() < 0.002 * 20
    tr40 = load_trace(path, n_rods=40)
    np.testing.assert_allclose(tr40.phi[:, ::2], phi, atol=1e-9)
    np.testing.assert_allclose(tr40.phi[:, 1::2], phi, atol=1e-9)


def write_imagej(folder: Path, pos_img, *, style="tab", names=None):
    folder.mkdir()
    for k, pts in enumerate(pos_img):
        name = names[k] if names else f"frame{k + 1}.txt"
        if style == "tab":
            lines = [" \tX\tY"] + [f"{j + 1}\t{fmt(x)}\t{fmt(y)}" for j, (x, y) in enumerate(pts)]
        elif style == "csv":
            lines = ["X,Y"] + [f"{fmt(x)},{fmt(y)}" for x, y in pts]
        else:  # "Save XY Coordinates": no header
            lines = [f"{fmt(x)}\t{fmt(y)}" for x, y in pts]
        (folder / name).write_text("\n".join(lines) + "\n")
    return folder


@pytest.mark.parametrize("style", ["tab", "csv", "bare"])
def test_imagej_folder_round_trip_natural_order(tmp_path, style):
    t, phi = beat(12)
    img = to_image(chain_positions(phi) * 0.5, wall=0.6)
    folder = write_imagej(tmp_path / "roi", img, style=style)
    (folder / "notes.png").write_bytes(b"\x89PNG....")  # ignored: not a coordinate file
    tr = load_trace(folder, fps=500.0, wall_angle=0.6)
    assert tr.meta["format"] == "imagej-xy"
    names = [Path(f).name for f in tr.meta["files"]]
    assert names[:3] == ["frame1.txt", "frame2.txt", "frame3.txt"]
    assert Path(tr.meta["files"][-1]).name == "frame12.txt"  # natural, not lexicographic
    assert np.abs(tr.phi - phi).max() < 1e-6
    np.testing.assert_allclose(tr.time, t)


def test_imagej_zip_estimated_wall_and_default_fps(tmp_path):
    t, phi = beat(30)
    true_wall = -0.5
    img = to_image(chain_positions(phi) * 0.5, wall=true_wall)
    folder = write_imagej(tmp_path / "roi", img)
    zpath = tmp_path / "roi.zip"
    with zipfile.ZipFile(zpath, "w") as zf:
        for f in sorted(folder.iterdir(), reverse=True):
            zf.write(f, f"roi/{f.name}")
    with pytest.warns(CiliaWarning, match="no fps"):
        tr = load_trace(zpath, n_rods=10)
    assert tr.phi.shape == (30, 10)
    assert tr.meta["wall_angle_source"] == "estimated"
    # The estimator turns with the image: same answer as on the wall-frame polylines.
    own = estimate_wall_angle(list(chain_positions(phi)))
    assert abs(tr.meta["wall_angle"] - (true_wall + own)) < 1e-3
    assert abs(own) < np.radians(15)  # this beat is tilted and lopsided on purpose
    assert tr.meta["units"] == "px"


def test_single_imagej_file_points_to_folder(tmp_path):
    t, phi = beat(3)
    folder = write_imagej(tmp_path / "roi", to_image(chain_positions(phi)))
    with pytest.raises(CiliaInputError, match="folder or .zip"):
        load_trace(folder / "frame1.txt")


@pytest.mark.parametrize("n", [10, 20, 40])
@pytest.mark.filterwarnings("ignore::cilia_core.errors.CiliaWarning")
def test_sample_rediscretised(n):
    tr = load_trace(SAMPLE, n_rods=n)
    assert tr.phi.shape == (120, n)
    assert tr.meta["length_um"] == pytest.approx(10.0, rel=0.01)
    # only N above the 20 traced segments is warned about
    assert len(tr.warnings) == (n > 20) and all("traced segments" in w for w in tr.warnings)
    # The chain follows the traced shape: compare tips with the 20-segment trace.
    ref = load_trace(SAMPLE, n_rods=20)
    tip = chain_positions(tr.phi)[:, -1] / n
    tip_ref = chain_positions(ref.phi)[:, -1] / 20
    assert np.abs(tip - tip_ref).max() < 0.02
    # Base at the wall, cilium above it.
    assert (chain_positions(tr.phi)[:, 1:, 1] > 0).all()


def test_length_variation_2x_does_not_break(tmp_path):
    t, phi = beat(45)
    scale = 1.0 + 0.5 * np.sin(2 * np.pi * np.arange(45) / 7.3) + 0.5 * (np.arange(45) % 9 == 0)
    pos = chain_positions(phi) * 0.5 * scale[:, None, None]
    path = write_long(tmp_path / "v.csv", t, pos)
    assert scale.max() / scale.min() > 2
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tr = load_trace(path, wall_angle=0.0)
    raised = [str(w.message) for w in caught if issubclass(w.category, CiliaWarning)]
    assert len(raised) == 11 and "median length" in raised[0] and "more warnings" in raised[-1]
    off = tr.meta["off_length_frames"]
    assert len(off) > 10 and len(tr.warnings) == len(off)
    assert "frame" in tr.warnings[0] and "×" in tr.warnings[0]
    np.testing.assert_allclose(tr.phi, phi, atol=1e-6)  # scaling keeps the shape exactly
    cut = load_quiet(path, wall_angle=0.0, length_policy="truncate")
    assert np.isfinite(cut.phi).all() and cut.phi.shape == phi.shape
    est = estimate_period(tr.time, tr.phi)
    assert est.period == pytest.approx(15 / 500.0, rel=0.005)


def test_fit_rediscretised_sample():
    """The same traced beat at N = 10, 20 and 40 fits sensibly, with K for every rod."""
    from cilia_core.pipeline import fit
    from cilia_core.problems import K_REL_MAX

    k_mean, variance = {}, {}
    for n in (10, 20, 40):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            trace = load_trace(SAMPLE, n_rods=n)
        finer = [w for w in caught if "traced segments" in str(w.message)]
        assert bool(finer) == (n > 20)  # the sample is traced in 20 segments
        result = fit(trace, n_intervals=50)  # the L these bounds were measured at
        assert result.K.shape == (n,) and np.isfinite(result.K).all()
        assert result.period == pytest.approx(0.040, rel=0.005)
        k_mean[n] = result.K_mean
        variance[n] = float(np.mean(np.var(trace.phi, axis=0)))
    # Requirements, not measured values. K_i is the mean squared angle error (rad²) of the
    # verified beat. Where every hinge falls on a traced point (N ≤ 20, the sample's 20
    # segments) the fit must reproduce the beat within hand-tracing error, 3° RMS (the
    # upper end of the 1-3° that tracing errs, problems.py). At N = 40 every other hinge lies
    # inside a traced segment and hardly bends, so its c and ψ⁰ are undetermined and the
    # tip drifts; the fit must still not be flagged as diverged (K_mean below K_REL_MAX of
    # the beat's own angle variance, i.e. it keeps more than half the RMS motion).
    tracing_error = np.deg2rad(3.0) ** 2
    assert k_mean[10] < tracing_error and k_mean[20] < tracing_error
    assert k_mean[40] < K_REL_MAX * variance[40]


# --------------------------------------------------------------------------- bad input


def write(tmp_path, text, name="bad.csv"):
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text)
    return p


def long_text(n_frames=5, drop=None, extra=""):
    t, phi = beat(n_frames)
    pos = chain_positions(phi)
    rows = ["time,point,x,y"]
    for k in range(n_frames):
        for j, (x, y) in enumerate(pos[k]):
            if drop is not None and drop(k, j):
                continue
            rows.append(f"{t[k]:.4f},{j},{x:.5f},{y:.5f}")
    return "\n".join(rows) + "\n" + extra


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"", "empty"),
        ("# only a comment\n\n", "empty"),
        ("time,point,x,y\n", "no data rows"),
        (b"\x89PNG\r\n\x1a\n\x00\x00", "PNG image"),
        (bytes(range(256)) * 4, "binary"),
        ("time;point;x;y\n0;0;0,0;0,0\n", "semicolons and numbers use decimal commas"),
        ("time;point;x;y\n0;0;0;0\n", "semicolons"),
        ("time\tpoint\tx\ty\n0\t0\t0,5\t1\n", "decimal comma"),
        ("time,point,x,y\n0,0,0,5,1,5\n", "decimal commas"),
        ('time,point,x,y\n0,0,"0,5",1\n', "decimal comma"),
        ("time|point|x|y\n0|0|0|0\n", "single column"),
        ("a,b,c\n1,2,3\n", "unknown columns"),
        ("1,2,3,4,5\n", "5 unnamed columns"),
    ],
)
def test_unreadable_files(tmp_path, content, match):
    with pytest.raises(CiliaInputError, match=match) as err:
        load_trace(write(tmp_path, content))
    assert "bad.csv" in str(err.value)


def test_missing_base_point(tmp_path):
    path = write(tmp_path, long_text(drop=lambda k, j: k == 2 and j == 0))
    with pytest.raises(CiliaInputError, match=r"line \d+: time 0.004 has no point 0 \(the base\)"):
        load_trace(path)


def test_duplicate_times_long(tmp_path):
    text = long_text(3)
    dup = text.splitlines()[1:4]  # part of frame 0 pasted again
    path = write(tmp_path, text + "\n".join(dup) + "\n")
    with pytest.raises(CiliaInputError, match=r"line \d+: time 0 has point 0 twice.*duplicate"):
        load_trace(path)


def test_duplicate_times_poon(tmp_path):
    rows = [f"{j},{j * 0.1},{-j * 1.0},{k}" for k in (0, 1, 0) for j in range(4)]
    path = write(tmp_path, "\n".join(rows))
    with pytest.raises(CiliaInputError, match=r"line 9: time 0 appears again \(first at line 1\)"):
        load_trace(path)


def test_duplicate_times_angle_table(tmp_path):
    path = write(tmp_path, "time,phi_1,phi_2\n0,0.1,0.2\n0.1,0.2,0.3\n0.1,0.3,0.3\n0.2,0,0\n")
    with pytest.raises(CiliaInputError, match=r"line 4: time 0.1 repeats line 3"):
        load_trace(path)


def test_frame_with_too_few_points(tmp_path):
    path = write(tmp_path, long_text(drop=lambda k, j: k == 1 and j > 1))
    with pytest.raises(CiliaInputError, match=r"time 0.002 \(line \d+\): only 2 point"):
        load_trace(path)


def test_imagej_frame_with_too_few_points(tmp_path):
    t, phi = beat(4)
    folder = write_imagej(tmp_path / "roi", to_image(chain_positions(phi)))
    (folder / "frame3.txt").write_text(" \tX\tY\n1\t3\t4\n2\t5\t6\n")
    with pytest.raises(CiliaInputError, match=r"frame3.txt.*only 2 point"):
        load_trace(folder, fps=100.0)


@pytest.mark.parametrize(("value", "match"), [
    ("nan", "NaN or infinite value 'nan'"),
    ("inf", "NaN or infinite value 'inf'"),
    ("-Infinity", "NaN or infinite"),
    ("", "empty value"),
    ("abc", "'abc' is not a number"),
])
def test_nan_inf_and_text_values(tmp_path, value, match):
    text = long_text(4).splitlines()
    k = 30
    fields = text[k].split(",")
    fields[2] = value
    text[k] = ",".join(fields)
    path = write(tmp_path, "\n".join(text))
    with pytest.raises(CiliaInputError, match=rf"line {k + 1}, column 'x': {match}"):
        load_trace(path)


def test_nan_in_angle_table(tmp_path):
    path = write(tmp_path, "time,phi_1\n0,0.1\n0.1,NaN\n0.2,0\n")
    with pytest.raises(CiliaInputError, match=r"line 3, column 'phi_1': NaN"):
        load_trace(path)


def test_huge_coordinates(tmp_path):
    text = long_text(4).splitlines()
    fields = text[12].split(",")
    fields[3] = "3.2e7"
    text[12] = ",".join(fields)
    with pytest.raises(CiliaInputError, match=r"line 13: y = 3.2e\+07.*wrong units"):
        load_trace(write(tmp_path, "\n".join(text)))


def test_angles_in_degrees(tmp_path):
    path = write(tmp_path, "time,phi_1\n0,10\n0.1,45\n0.2,80\n")
    with pytest.raises(CiliaInputError, match="degrees"):
        load_trace(path)


def test_file_over_size_limit(tmp_path):
    path = write(tmp_path, long_text(5))
    with pytest.raises(CiliaInputError, match=r"over the limit .*max_bytes"):
        load_trace(path, max_bytes=1000)
    t, phi = beat(4)
    folder = write_imagej(tmp_path / "roi", to_image(chain_positions(phi)))
    with pytest.raises(CiliaInputError, match="max_bytes"):
        load_trace(folder, fps=1.0, max_bytes=500)


def test_excel_and_missing_files(tmp_path):
    x = tmp_path / "book.xlsx"
    with zipfile.ZipFile(x, "w") as zf:
        zf.writestr("[Content_Types].xml", "<Types/>")
    with pytest.raises(CiliaInputError, match="Excel"):
        load_trace(x)
    with pytest.raises(CiliaInputError, match="no such file"):
        load_trace(tmp_path / "nope.csv")
    (tmp_path / "emptydir").mkdir()
    with pytest.raises(CiliaInputError, match="no coordinate files"):
        load_trace(tmp_path / "emptydir")


@pytest.mark.parametrize("kw", [
    {"n_rods": 0}, {"n_rods": 2.5}, {"fps": -1.0}, {"pixel_size": 0.0},
    {"length_policy": "stretch"}, {"period": float("nan")}, {"wall_angle": float("inf")},
])
def test_bad_options(kw):
    with pytest.raises(CiliaInputError):
        load_trace(SAMPLE, **kw)


def test_nothing_half_loaded(tmp_path):
    """A length warning early and an error late: the error wins, no warning escapes."""
    text = long_text(6).splitlines()
    t, phi = beat(6)
    long_frame = chain_positions(phi)[0] * 3
    text[1:22] = [f"{0.0},{j},{x:.5f},{y:.5f}" for j, (x, y) in enumerate(long_frame)]
    text[-1] = text[-1].rsplit(",", 1)[0] + ",nan"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(CiliaInputError, match="NaN"):
            load_trace(write(tmp_path, "\n".join(text)))
    assert not [w for w in caught if issubclass(w.category, CiliaWarning)]


# --------------------------------------------------------------------------- period


def periodic_signal(fpb, n_beats, *, noise_deg=1.0, seed=0, n_rods=10):
    rng = np.random.default_rng(seed)
    period = 0.04
    dt = period / fpb
    n = int(round(fpb * n_beats))
    t = 0.3 + dt * np.arange(n)
    th = 2 * np.pi * (t[:, None] / period + rng.uniform())
    i = np.arange(n_rods)[None, :]
    phi = 0.8 * np.sin(th - 0.3 * i) + 0.3 * np.sin(2 * th + 0.5 - 0.2 * i) + 0.15 * np.cos(3 * th)
    return t, phi + rng.normal(0, np.radians(noise_deg), phi.shape), period


@pytest.mark.parametrize("fpb", [13.0, 13.4])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_period_13_frames_per_beat(fpb, seed):
    t, phi, period = periodic_signal(fpb, 3, seed=seed)
    est = estimate_period(t, phi)
    assert est.method == "autocorrelation"
    assert abs(est.period / period - 1) < 0.005
    assert est.confidence > 0.8
    assert est.n_beats == pytest.approx(3, rel=0.02)


def test_period_short_trace_is_one_beat():
    t, phi, period = periodic_signal(20, 1)
    est = estimate_period(t, phi)
    assert est.method == "span"
    assert est.period == pytest.approx(t[-1] - t[0] + (t[1] - t[0]))
    assert est.confidence < 0.3


def test_period_override_and_too_few_frames():
    t, phi, _ = periodic_signal(13, 3)
    est = estimate_period(t, phi, period=0.05)
    assert (est.method, est.period, est.confidence) == ("given", 0.05, 1.0)
    with pytest.raises(CiliaInputError, match="at least 3 frames"):
        estimate_period(t, phi, period=2.5 * (t[1] - t[0]))
    alternating = np.tile([[0.3], [-0.3]], (20, 1))
    with pytest.raises(CiliaInputError, match="at least 3 frames"):
        estimate_period(np.arange(40) * 0.01, alternating)
    with pytest.raises(CiliaInputError, match="do not change"):
        estimate_period(np.arange(40) * 0.01, np.zeros((40, 3)))


def test_period_override_through_load_trace():
    tr = load_trace(SAMPLE, period=0.04)
    assert tr.period == 0.04
    with pytest.raises(CiliaInputError, match="at least 3 frames"):
        load_trace(SAMPLE, period=0.002)


def test_fold_beats_reports_the_odd_beat():
    t, phi, period = periodic_signal(13.4, 4, noise_deg=0.5)
    phi = phi.copy()
    odd = (t - t[0] >= 2 * period) & (t - t[0] < 3 * period)
    phi[odd] += 0.15  # beat 2 drifts off
    rep = fold_beats(t, phi, period)
    assert rep.n_beats == 4 and rep.worst_beat == 2
    assert rep.beat_rms[2] > 2 * np.delete(rep.beat_rms, 2).max()
    assert rep.beat_frames.sum() == len(t)
    assert rep.mean_phi.shape == (100, phi.shape[1])
    assert ((rep.phase >= 0) & (rep.phase < 1)).all()


def test_one_percent_period_error_smears_the_beat():
    t, phi, period = periodic_signal(13, 3, noise_deg=0.5)
    good = fold_beats(t, phi, period).rms
    bad = fold_beats(t, phi, 1.01 * period).rms
    assert bad > 1.5 * good


def test_utf16_and_float_n_rods(tmp_path):
    t, phi = beat(6)
    text = long_text(6)
    path = write(tmp_path, text.encode("utf-16"))
    tr = load_trace(path, n_rods=20.0, wall_angle=0.0)
    assert tr.phi.shape == (6, 20)
