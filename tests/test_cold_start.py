"""Issue 15, the cold ``cilia fit``: what the fit path imports, and the replacements that let
it skip scipy.signal/scipy.stats and pandas, checked against the originals."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from cilia_core.period import bounded_minimum, peak_right_edges


def _scipy_right_edges(x: np.ndarray) -> np.ndarray:
    from scipy.signal import find_peaks

    return find_peaks(x, plateau_size=1)[1]["right_edges"]


@pytest.mark.parametrize("seed", range(40))
def test_peak_right_edges_match_scipy(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 60))
    # few distinct levels, so that flat tops, flat bottoms and plateaus at the ends occur
    x = rng.integers(0, 4, n).astype(float) if seed % 2 else rng.standard_normal(n)
    if seed % 5 == 0 and n > 3:
        x[rng.integers(0, n)] = np.nan
    for v in (x, -x):
        got, want = peak_right_edges(v), _scipy_right_edges(v)
        np.testing.assert_array_equal(got, want)
        assert got.dtype == want.dtype


def test_peak_right_edges_autocorrelation_of_a_beat():
    t = np.arange(400) / 37.3
    r = np.cos(2 * np.pi * t) * np.exp(-t / 9) + 0.01 * np.sin(17 * t)
    np.testing.assert_array_equal(peak_right_edges(r), _scipy_right_edges(r))
    np.testing.assert_array_equal(peak_right_edges(-r), _scipy_right_edges(-r))


def _scipy_bounded(func, lo, hi, xatol):
    from scipy.optimize import minimize_scalar

    res = minimize_scalar(func, bounds=(lo, hi), method="bounded", options={"xatol": xatol})
    return float(res.x), float(res.fun), int(res.nfev)


@pytest.mark.parametrize("seed", range(30))
def test_bounded_minimum_matches_scipy(seed):
    """The period's Brent search is scipy's bounded method step by step: the same x, f(x) and
    number of evaluations, on smooth, kinked, flat, multimodal and edge-minimum functions."""
    rng = np.random.default_rng(seed)
    c, w = rng.uniform(-2, 2), rng.uniform(0.1, 5)
    funcs = [
        lambda x: (x - c) ** 2,
        lambda x: abs(x - c) + 0.1 * np.sin(w * x),
        lambda x: np.cos(w * x) + 0.01 * x,
        lambda x: max(0.0, x - c),  # flat to the left: ties
        lambda x: float(np.exp(x)),  # the minimum at the lower bound
    ]
    lo, hi = sorted(rng.uniform(-3, 3, 2))
    xatol = float(10.0 ** rng.uniform(-12, -3))
    for f in funcs:
        calls: list[float] = []

        def counted(x, f=f, calls=calls):
            calls.append(x)
            return f(x)

        x, fx = bounded_minimum(counted, lo, hi, xatol=xatol)
        assert (x, fx, len(calls)) == _scipy_bounded(f, lo, hi, xatol)


def test_fit_path_skips_unused_heavy_modules():
    """A ``cilia fit`` of the sample imports neither the diagnosis nor scipy.stats, scipy.signal,
    scipy.optimize, pandas, the app or plotting (they cost most of the cold start, issue 15)."""
    code = (
        "import sys, io, contextlib\n"
        "from cilia_core import cli\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    rc = cli.main(['fit', 'sample_data/ciliary_beat.csv'])\n"
        "heavy = ['cilia_core.diagnose', 'cilia_core.calibrate', 'scipy.stats', 'scipy.signal',\n"
        "         'scipy.optimize',\n"
        "         'pandas', 'app', 'viser', 'plotly', 'matplotlib', 'dask', 'sympy']\n"
        "print(rc, [m for m in heavy if m in sys.modules])\n"
    )
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                         timeout=300, check=True).stdout.split("\n")[-2]
    assert out == "0 []"


def test_console_script_runs_main_with_the_collector_frozen(tmp_path):
    """``cilia`` is :func:`cli.run`: main's exit status, with the imported objects frozen out
    of the garbage collector (issue 15's cold start); ``cli.main`` in-process leaves gc alone."""
    import gc
    import tomllib
    from pathlib import Path

    from cilia_core import cli

    root = Path(__file__).resolve().parents[1]
    scripts = tomllib.loads((root / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["cilia"] == "cilia_core.cli:run"
    code = (
        "import gc, sys, io, contextlib\n"
        "from cilia_core import cli\n"
        "seen = []\n"
        "main = cli.main\n"
        "def spy(argv=None):\n"
        "    seen.append(gc.get_freeze_count())\n"
        "    return main(argv)\n"
        "cli.main = spy\n"
        "sys.argv = ['cilia'] + sys.argv[1:]\n"
        "try:\n"
        "    with contextlib.redirect_stdout(io.StringIO()):\n"
        "        cli.run()\n"
        "except SystemExit as exc:\n"
        "    print(exc.code, seen[0] > 1000, gc.get_freeze_count() >= seen[0])\n"
    )
    run = lambda *a: subprocess.run([sys.executable, "-c", code, *a], cwd=root,  # noqa: E731
                                    capture_output=True, text=True, timeout=300, check=True)
    assert run("fit", "sample_data/ciliary_beat.csv").stdout.split("\n")[-2] == "0 True True"
    bad = tmp_path / "bad.csv"
    bad.write_text("not,a\ntrace,at all\n")
    assert run("fit", str(bad)).stdout.split("\n")[-2] == "2 True True"
    before = gc.get_freeze_count()
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    assert gc.get_freeze_count() == before


# ---------------------------------------------------------------- tables without pandas
_OLD_PLAIN = __import__("re").compile(r"[+-]?(?:\d+\.?\d*|\.\d+)")


def _row_by_row(lines: list[bytes], width: int, sep: str | None):
    """The rule of the row-by-row parser this replaces (formats.table._small): the oracle."""
    out = np.empty((len(lines), width))
    for i, line_b in enumerate(lines):
        if line_b.translate(None, b"0123456789+-. \t,"):
            return None
        line = line_b.decode()
        fields = line.split() if sep is None else line.rstrip(sep + " \r").split(sep)
        if len(fields) != width:
            return None
        for j, f in enumerate(fields):
            f = f.strip()
            if not _OLD_PLAIN.fullmatch(f) or sum(c.isdigit() for c in f) > 15:
                return None
            out[i, j] = float(f)
    return out


def _random_cell(rng) -> str:
    r = rng.random()
    digits = "".join(rng.choice(list("0123456789"), int(rng.integers(1, 18))))
    if r < 0.6:
        k = int(rng.integers(0, len(digits) + 1))
        cell = rng.choice(["", "-", "+"]) + digits[:k] + rng.choice([".", ""]) + digits[k:]
    else:
        cell = rng.choice(["", ".", "-", "1e3", "nan", "1.2.3", "--1", "1-", "x", digits, "+.", "5."])
    return str(rng.choice(["", " ", "\t", "  "])) + cell + str(rng.choice(["", " ", "\t"]))


@pytest.mark.parametrize("sep", [",", "\t", " ", None])
@pytest.mark.parametrize("seed", range(60))
def test_plain_tables_parse_as_row_by_row_and_pandas(sep, seed):
    from cilia_core.formats.table import _fast, _plain

    rng = np.random.default_rng(seed)
    width, n_rows = int(rng.integers(1, 6)), int(rng.integers(1, 30))
    clean = seed % 3 == 0  # a third of the tables are all plain numbers, the rest may not be
    lines = []
    for _ in range(n_rows):
        cells = [_random_cell(rng) for _ in range(width + int(rng.random() < 0.05))]
        if clean:
            cells = [f"{rng.standard_normal() * 10.0 ** rng.integers(-3, 4):.{rng.integers(0, 8)}f}"
                     for _ in range(width)]
        joiner = " " if sep is None else sep
        line = joiner.join(cells)
        if sep is not None and rng.random() < 0.2:
            line += str(rng.choice([sep, sep + " ", " ", sep * 2]))
        lines.append(line.encode())
    body = b"\n".join(lines)
    want = _row_by_row(lines, width, sep)
    got = _plain(body, n_rows, width, sep)
    if want is None:
        assert got is None
        return
    assert got is not None
    assert got.tobytes() == want.tobytes()
    if sep != " ":  # pandas reads runs of blanks as one separator: not a table it is given
        pd_values = _fast(body, sep)
        if pd_values is not None and pd_values.shape == got.shape:
            assert pd_values.tobytes() == got.tobytes()


def test_sample_table_parses_as_pandas_did():
    from pathlib import Path

    from cilia_core.formats.table import _fast, _plain

    root = Path(__file__).resolve().parents[1]
    raw = (root / "sample_data" / "ciliary_beat.csv").read_bytes()
    rows = [ln for ln in raw.split(b"\n") if ln and not ln.startswith(b"#")][1:]
    body = b"\n".join(rows)
    got = _plain(body, len(rows), 5, ",")
    assert got is not None and got.shape == (2520, 5)
    assert got.tobytes() == _fast(body, ",").tobytes()
