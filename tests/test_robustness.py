"""Hostile input (issue 12): one error type, short messages, bounded work, no hang.

The property-based test mutates the shipped samples with hypothesis and loads each
mutant in-process; the corpus test runs the hand-made cases (every case issue 12
names) through the killable worker the app uses, so a hang or a memory blow-up
fails the test instead of stalling it. ``benchmarks/bench_robustness.py`` runs the
full corpus (crafted + 150 seeded mutations) and reports the classes.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from pathlib import Path

import hostile_inputs as hi  # noqa: E402  (tests/ is on sys.path)
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cilia_core.errors import CiliaInputError
from cilia_core.formats import MAX_MESSAGE, load_trace
from cilia_core.isolated import load_isolated, measure_load
from cilia_core.pipeline import fit

SAMPLE_BYTES = {p.name: p.read_bytes() for p in hi.SAMPLES}


def assert_clean(exc: BaseException) -> None:
    assert isinstance(exc, CiliaInputError), f"{type(exc).__name__}: {exc}"
    assert len(str(exc)) <= MAX_MESSAGE, f"{len(str(exc))} characters"


# --------------------------------------------------------------- property-based
_edits = st.lists(
    st.tuples(
        st.sampled_from(["flip", "delete", "duplicate", "field", "directive", "truncate", "insert"]),
        st.integers(min_value=0, max_value=10**6),
        st.binary(min_size=0, max_size=12),
    ),
    min_size=1,
    max_size=4,
)
_FIELDS = [b"nan", b"inf", b"-inf", b"1e309", b"", b"abc", b"1,5", b"-0", b"1e-320", b"9" * 40, b'"']
_DIRECTIVES = [b"# fps: 0", b"# fps: -1000", b"# fps: nan", b"# wall_angle: inf", b"# wall_angle: nan",
               b"# fps: 1e308", b"# units: um", b"# y_axis: down"]


def apply(data: bytes, edits: list[tuple[str, int, bytes]]) -> bytes:
    lines = data.split(b"\n")
    for op, pos, blob in edits:
        i = pos % len(lines)
        if op == "flip" and lines[i]:
            b = bytearray(lines[i])
            b[pos % len(b)] = blob[0] if blob else 0
            lines[i] = bytes(b)
        elif op == "delete" and len(lines) > 1:
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "field":
            fields = lines[i].split(b",")
            fields[pos % len(fields)] = _FIELDS[pos % len(_FIELDS)]
            lines[i] = b",".join(fields)
        elif op == "directive":
            lines.insert(0, _DIRECTIVES[pos % len(_DIRECTIVES)])
        elif op == "truncate":
            lines = lines[: max(1, i)]
        else:
            lines[i] = lines[i][: pos % (len(lines[i]) + 1)] + blob + lines[i][pos % (len(lines[i]) + 1) :]
    return b"\n".join(lines)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(sorted(SAMPLE_BYTES)), edits=_edits)
def test_mutated_samples_load_or_fail_cleanly(tmp_path, name, edits):
    path = tmp_path / name
    path.write_bytes(apply(SAMPLE_BYTES[name], edits))
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            trace = load_trace(path)
        except Exception as exc:
            assert_clean(exc)
            assert name in str(exc), "the message names the file"
            return
        finally:
            assert time.perf_counter() - t0 < 20, "a small file loads in seconds"
        assert np.isfinite(trace.phi).all() and np.all(np.diff(trace.time) > 0)


# --------------------------------------------------------------- the corpus, in a killable worker
@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return {c.name: c for c in hi.crafted(tmp_path_factory.mktemp("hostile"))}


def test_corpus_has_the_issues_cases(corpus):
    for name in ("dup_phi_columns", "wall_angle_nan", "wall_angle_inf", "zip_corrupt_deflate", "million_columns",
                 "fps_directive_-1000", "fps_directive_0", "utf32_bom", "zip_truncated_half", "truncated_18_rows",
                 "one_rod_table"):
        assert name in corpus
    assert len(corpus) >= 80


def fixed_allowance(tmp_path: Path) -> float:
    """What any load costs (see MEMORY_FACTOR), MB: the larger peak of loading the shipped
    sample by each parser. Its plain decimals skip pandas (formats.table._plain, issue 15),
    so the same sample with one 17-digit cell, which only pandas reads, is loaded as well."""
    plain = measure_load(hi.SAMPLE, timeout=SECONDS_PER_LOAD)
    lines = hi.SAMPLE.read_bytes().split(b"\n")
    k = next(i for i, ln in enumerate(lines) if ln[:1].isdigit())  # the first data row
    lines[k] = lines[k] + b"0000000000001"  # its last cell gets 17 significant digits
    path = tmp_path / "sample_read_by_pandas.csv"
    path.write_bytes(b"\n".join(lines))
    by_pandas = measure_load(path, timeout=SECONDS_PER_LOAD)
    assert plain.outcome == by_pandas.outcome == "ok"
    assert plain.peak_extra_mb is not None and by_pandas.peak_extra_mb is not None
    return max(plain.peak_extra_mb, by_pandas.peak_extra_mb)


def test_corpus_no_traceback_hang_or_blowup(corpus, tmp_path):
    """Every crafted case ends as a trace or a short CiliaInputError, within bounds."""
    fixed = fixed_allowance(tmp_path)  # what any load costs (see MEMORY_FACTOR)
    for case in corpus.values():
        if case.name.startswith("near_limits"):
            continue  # seconds each: the benchmark measures them
        report = measure_load(case.path, timeout=30.0, **case.options)
        assert report.outcome in ("ok", "error"), f"{case.name}: {report.outcome} {report.message}"
        if report.outcome == "error":
            assert len(report.message) <= MAX_MESSAGE, case.name
            assert "Traceback" not in report.message
        size = case.path.stat().st_size if case.path.is_file() and not case.path.is_symlink() else 0
        bound = MEMORY_FACTOR * size / 1e6 + fixed
        assert report.peak_extra_mb is None or report.peak_extra_mb <= bound, (case.name, report.peak_extra_mb)


#: Issue 12's requirement: "a 10 MB adversarial file costs at most about 10x its size in
#: memory and a few seconds". The fixed allowance is not a number picked here: it is the
#: peak of loading the shipped sample (74 kB) in the same worker, i.e. what any load costs
#: (library pages the child touches after the fork, the period fit) whatever the file; by
#: the parser that costs more, pandas or the plain-decimal one (:func:`fixed_allowance`).
MEMORY_FACTOR = 10
SECONDS_PER_LOAD = 20.0  # "a few seconds", with room for two shared, busy cores


def test_adversarial_files_cost_at_most_ten_times_their_size(tmp_path):
    """Files just under the caps (9 MB wide table, with a bad last cell, 4.5 MB long CSV) stay bounded."""
    fixed = fixed_allowance(tmp_path)
    wide = hi.near_limits_wide_text().encode()
    files = {
        "wide.csv": (wide, "ok"),
        "wide_bad.csv": (wide[: wide.rstrip().rfind(b",") + 1] + b"abc\n", "error"),
        "long.csv": (hi.near_limits_long_text().encode(), "ok"),
    }
    for name, (data, outcome) in files.items():
        path = tmp_path / name
        path.write_bytes(data)
        size_mb = len(data) / 1e6
        assert size_mb > 4
        r = measure_load(path, timeout=60.0)
        assert r.outcome == outcome, f"{name}: {r.outcome} {r.message}"
        bound = MEMORY_FACTOR * size_mb + fixed
        assert r.peak_extra_mb is not None and r.peak_extra_mb <= bound, (
            f"{name}: {r.peak_extra_mb:.0f} MB for a {size_mb:.1f} MB file (bound {bound:.0f} MB)")
        assert r.seconds < SECONDS_PER_LOAD, f"{name}: {r.seconds:.1f} s"
        if outcome == "error":  # found without holding the table as text: still the cell's place
            assert "line 1501, column 'phi_999'" in r.message and "'abc' is not a number" in r.message


def message(case) -> str:
    with pytest.raises(CiliaInputError) as info, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        load_trace(case.path, **case.options)
    assert_clean(info.value)
    return str(info.value)


@pytest.mark.parametrize(
    ("name", "words"),
    [
        ("dup_phi_columns", ["phi_2", "twice"]),
        ("dup_x_column", ["'x'", "twice"]),
        ("wall_angle_nan", ["wall_angle", "finite"]),
        ("wall_angle_inf", ["wall_angle", "finite"]),
        ("wall_angle_1e400", ["wall_angle"]),
        ("zip_corrupt_deflate", ["damaged compressed data"]),
        ("fps_directive_-1000", ["# fps:", "positive"]),
        ("fps_directive_0", ["# fps:", "positive"]),
        ("fps_directive_nan", ["# fps:"]),
        ("zip_truncated_half", ["truncated zip"]),
        ("zip_truncated_tail", ["zip"]),
        ("million_columns", ["line 1"]),
        ("many_lines", ["lines"]),
        ("many_frames", ["frames", "limit"]),
        ("many_points_one_frame", ["points", "limit"]),
        ("zip_bomb", ["limit"]),
        ("zip_many_members", ["frames", "limit"]),
    ],
)
def test_issue_cases_have_clear_messages(corpus, name, words):
    text = message(corpus[name])
    for w in words:
        assert w in text, text


@pytest.mark.skipif(not hasattr(os, "mkfifo") or not os.path.exists("/dev/zero"), reason="needs a FIFO and /dev/zero")
def test_only_regular_files_are_read(corpus):
    for name, kind in (("fifo_no_writer", "pipe"), ("symlink_dev_zero", "device"), ("symlink_dev_urandom", "device")):
        t0 = time.perf_counter()
        assert kind in message(corpus[name])
        assert time.perf_counter() - t0 < 2


def test_utf32_is_read_like_utf8(corpus):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = load_trace(corpus["utf32_bom"].path)
        b = load_trace(hi.SAMPLE)
    np.testing.assert_allclose(a.phi, b.phi)


def test_truncated_trace_is_flagged(corpus):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        short = load_trace(corpus["truncated_18_rows"].path)
        whole = load_trace(hi.ANGLES)
    assert short.meta["beat_closed"] is False
    assert any("part of a beat" in w for w in short.warnings)
    assert whole.meta["beat_closed"] is True and not whole.warnings


def test_one_rod_fit_is_refused(corpus):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trace = load_trace(corpus["one_rod_table"].path)
    with pytest.raises(CiliaInputError, match="N = 1"):
        fit(trace, n_intervals=5)


@pytest.mark.parametrize(
    "opts",
    [{"fps": 0.0}, {"fps": math.nan}, {"fps": "fast"}, {"wall_angle": math.inf}, {"pixel_size": -1.0},
     {"n_rods": 0}, {"n_rods": 2.5}, {"n_rods": math.nan}, {"period": -1.0}, {"length_policy": "x"},
     {"n_rods": 201}, {"n_rods": 10**6}],
)
def test_bad_options_are_input_errors(opts):
    """A million rods is refused before the resampling (it was still resampling after
    120 s; only the fit refused N > 200)."""
    t0 = time.perf_counter()
    with pytest.raises(CiliaInputError) as info:
        load_trace(hi.SAMPLE, **opts)
    assert_clean(info.value)
    assert time.perf_counter() - t0 < 10.0
    if opts.get("n_rods", 0) > 200:
        assert "at most 200" in str(info.value)


@pytest.mark.parametrize("kw, words", [
    (dict(n_jobs=0), "n_jobs (worker processes) must be an integer in 1…"),
    (dict(n_jobs=-3), "got -3"),
    (dict(n_jobs=10**5), "4 × this machine's cores), got 100000"),
    (dict(n_jobs=1.5), "got 1.5"),
    (dict(seed=-1), "seed must be an integer ≥ 0, got -1"),
    (dict(seed=0.5), "got 0.5"),
])
def test_bad_diagnose_options_are_refused_by_name(kw, words):
    """``n_jobs`` was clamped to 1 below and taken as given above (100000 worker processes
    asked for); a negative seed reached numpy's generator inside the workers."""
    import importlib
    import re

    dg = importlib.import_module("cilia_core.diagnose")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trace = load_trace(hi.ANGLES)
    with pytest.raises(CiliaInputError, match=re.escape(words)):
        dg.diagnose(trace, calibrate=False, **kw)


@pytest.mark.parametrize("kw, words", [
    (dict(n_rods=0), "N rods (--rods): 0 is not a number in 2…200"),
    (dict(n_rods=9999), "9999 is not a number in 2…200"),
    (dict(n_intervals=0), "L intervals (--intervals): 0 is not a number in 2…250"),
])
def test_serve_refuses_bad_starting_settings_before_it_starts(kw, words):
    """``cilia serve --rods 0`` served the trace's own N, and 9999 failed every tab's fit."""
    import re

    from app.server import serve

    with pytest.raises(CiliaInputError, match=re.escape(words)):
        serve(hi.ANGLES, port=0, block=False, verbose=False, **kw)


@pytest.mark.parametrize("bad", [{"damping": "x"}, {"damping": math.nan}, {"stiffness_max": None},
                                 {"smoothing": math.inf}, {"n_rods": 1}, {"n_rods": 2.5}])
def test_bad_fit_options_are_input_errors(bad):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trace = load_trace(hi.ANGLES)
    with pytest.raises(CiliaInputError):
        fit(trace, **{"n_intervals": 5, **bad})


def test_message_is_short_even_for_a_long_path(tmp_path):
    deep = tmp_path / ("d" * 200) / ("e" * 200)
    deep.mkdir(parents=True)
    p = deep / "broken.csv"
    p.write_bytes(b"a,b\n1,2\n")
    with pytest.raises(CiliaInputError) as info:
        load_trace(p)
    assert_clean(info.value)


def test_worker_is_killed_on_the_time_limit(tmp_path):
    """A load that takes too long is stopped; the caller gets a CiliaInputError."""
    path = tmp_path / "slow.csv"
    path.write_bytes(hi.ANGLES.read_bytes())
    t0 = time.perf_counter()
    with pytest.raises(CiliaInputError, match="longer than"):
        load_isolated(path, timeout=0.001)
    assert time.perf_counter() - t0 < 10
    assert load_isolated(path).n_rods == 8  # and the next load works


def test_corpus_builder_makes_over_200_cases(tmp_path: Path):
    cases = hi.crafted(tmp_path / "c") + hi.mutated(tmp_path / "m", count=120)
    assert len(cases) >= 200


def test_imagej_zips_are_capped_before_their_per_frame_parsing(tmp_path):
    """One file per frame costs ~1 ms each: past 5,000 frames the zip is refused at once,
    by name, before any member is parsed (requirement: a few seconds, issue 12)."""
    from cilia_core.errors import CiliaInputError
    from cilia_core.formats import load_trace

    big = tmp_path / "many.zip"
    big.write_bytes(hi.zip_of(5_001))
    t0 = time.perf_counter()
    with pytest.raises(CiliaInputError, match="5,001 frames, over the limit of 5,000 one-file-per-frame"):
        load_trace(big, fps=100.0)
    assert time.perf_counter() - t0 < 5.0
