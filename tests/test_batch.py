"""Batch fitting: one summary row per trace, bad traces reported, locally and on Dask."""

from __future__ import annotations

import io
import math

import numpy as np
import pandas as pd
import pytest

from cilia_core.batch import CSV_COLUMNS, SUMMARY_NAME, read_summary, run_batch
from cilia_core.cli import main
from cilia_core.errors import CiliaInputError


@pytest.fixture(scope="module")
def traces(tmp_path_factory):
    """Two good angle tables (4 rods, 2 beats), one unreadable file and one missing path."""
    d = tmp_path_factory.mktemp("traces")
    paths = []
    for k, shift in enumerate((0.0, 0.3)):
        n = 60
        ph = 2 * np.pi * np.arange(n) / 30
        phi = np.stack([0.5 * np.cos(ph + shift + 0.2 * i) + 0.1 * i for i in range(4)], 1)
        df = pd.DataFrame({"time": np.arange(n) / 30 * 0.04, **{f"phi_{i + 1}": phi[:, i] for i in range(4)}})
        p = d / f"good_{k}.csv"
        df.to_csv(p, index=False)
        paths.append(p)
    bad = d / "bad.csv"
    bad.write_text("hello,world\n1,2\n")
    return [paths[0], bad, d / "missing.csv", paths[1]]


def _check_rows(rows, table, traces):
    assert [r.trace for r in rows] == [str(p) for p in traces]  # input order
    assert [r.status for r in rows] == ["ok", "error", "error", "ok"]
    assert [t["trace"] for t in table] == [str(p) for p in traces]
    for r, t in zip(rows, table, strict=True):
        assert tuple(t) == CSV_COLUMNS
        if r.ok:
            assert r.error == "" and r.n_rods == 4 and r.n_intervals == 10
            assert math.isfinite(r.K_mean) and r.K_mean < 1e-2
            assert abs(r.period_s - 0.04) < 1e-6
            assert r.t_total > 0 and r.t_verification > 0 and r.wall_s >= r.t_total
            assert float(t["K_mean"]) == pytest.approx(r.K_mean)
        else:
            assert r.error and t["error"] == r.error and t["K_mean"] == ""
    assert "unknown columns" in rows[1].error
    assert "no such file" in rows[2].error


def test_batch_local(traces, tmp_path):
    stream = io.StringIO()
    rows = run_batch(traces, out_dir=tmp_path / "out", n_intervals=10, progress=stream)
    _check_rows(rows, read_summary(tmp_path / "out" / SUMMARY_NAME), traces)
    # tqdm's bar: one refresh per finished trace, the last one complete and counting the failures
    last = stream.getvalue().split("\r")[-1]
    assert "100%" in last and "4/4" in last and "(2 failed)" in last


def test_batch_same_numbers_as_fit(traces, tmp_path):
    from cilia_core import fit, load_trace

    rows = run_batch(traces[:1], out_dir=tmp_path, n_intervals=10, progress=False)
    res = fit(load_trace(traces[0]), n_intervals=10)
    assert rows[0].K_mean == pytest.approx(res.K_mean, rel=1e-12)
    assert rows[0].residual_rms_rel == pytest.approx(res.residual_rms_rel, rel=1e-12)


def test_batch_dask_local_cluster(traces, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, host="127.0.0.1", protocol="tcp",
        dashboard_address=None,
    ) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        rows = run_batch(traces, out_dir=tmp_path / "dask", scheduler=address, n_intervals=10,
                         progress=io.StringIO())
    _check_rows(rows, read_summary(tmp_path / "dask" / SUMMARY_NAME), traces)
    local = run_batch(traces, out_dir=tmp_path / "local", n_intervals=10, progress=False)
    for a, b in zip(rows, local, strict=True):  # same numbers wherever the fit ran
        assert (a.K_mean is None and b.K_mean is None) or a.K_mean == pytest.approx(b.K_mean, rel=1e-12)


def test_batch_unreachable_scheduler(traces, tmp_path):
    pytest.importorskip("dask.distributed")
    with pytest.raises(CiliaInputError, match="cannot reach the Dask scheduler"):
        run_batch(traces[:1], out_dir=tmp_path, scheduler="tcp://127.0.0.1:9", timeout=2, progress=False)


def test_batch_without_dask(traces, tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_dask(name, *args, **kwargs):
        if name.startswith("dask"):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_dask)
    with pytest.raises(CiliaInputError, match=r"pip install 'dask\[distributed\]'"):
        run_batch(traces[:1], out_dir=tmp_path, scheduler="tcp://127.0.0.1:8786", progress=False)


def test_batch_bad_options(traces, tmp_path):
    with pytest.raises(CiliaInputError, match="intervals L"):
        run_batch(traces, out_dir=tmp_path, n_intervals=0, progress=False)
    with pytest.raises(CiliaInputError, match="no traces"):
        run_batch([], out_dir=tmp_path, progress=False)
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(CiliaInputError, match="directory"):
        run_batch(traces, out_dir=f, progress=False)


def test_cli_batch(traces, tmp_path, capsys):
    rc = main(["batch", *map(str, traces), "--out", str(tmp_path / "cli"), "-L", "10"])
    assert rc == 1  # two traces failed, the table is still written
    out = capsys.readouterr()
    assert "2 of 4 traces fitted" in out.out and "4/4" in out.err
    assert len(read_summary(tmp_path / "cli" / SUMMARY_NAME)) == 4
    rc = main(["batch", str(traces[0]), "--out", str(tmp_path / "one"), "-L", "10"])
    assert rc == 0
    assert main(["batch", str(traces[0]), "--out", str(tmp_path / "x"), "-L", "0"]) == 2


def test_batch_problems_are_columns(traces, tmp_path, capsys):
    """Issue 11: problems as columns; a frame-numbered trace has no period_s."""
    from cilia_core.handtrace import hand_trace

    hand = tmp_path / "hand.csv"
    hand_trace(n_frames=20, seed=4).write(hand)
    import warnings

    from cilia_core.errors import CiliaWarning

    with warnings.catch_warnings():  # the loader's warnings go to the table, not to stderr
        warnings.simplefilter("error", CiliaWarning)
        rows = run_batch([traces[0], hand], out_dir=tmp_path / "p", progress=False)
    table = read_summary(tmp_path / "p" / SUMMARY_NAME)
    assert table[0]["load_warnings"] == ""
    assert "no fps given" in table[1]["load_warnings"] and "median length" in table[1]["load_warnings"]
    assert [r.status for r in rows] == ["ok", "ok"]
    assert table[0]["fit_ok"] == "True" and table[0]["problems"] == ""
    assert table[1]["fit_ok"] == "False" and "units_assumed" in table[1]["problems"].split(";")
    assert table[1]["period_s"] == "" and table[1]["time_unit"] == "frames"
    assert float(table[1]["period"]) == pytest.approx(52, rel=0.05)
    assert "frames" in table[1]["problem_messages"]
    assert main(["batch", str(traces[0]), str(hand), "--out", str(tmp_path / "c")]) == 1
    n = table[1]["load_warnings"].count(" | ") + 1
    assert f"hand.csv: {n} loader warnings (first: " in capsys.readouterr().out


def test_batch_takes_fit_and_load_options(traces, tmp_path):
    """Batch fits with fit's own options (law, effects, λ, functional) and load's (fps),
    and the table records the law, the effects and their coefficients."""
    from cilia_core import fit, load_trace
    from cilia_core.handtrace import hand_trace

    kw = dict(n_intervals=10, control="smooth", effects=("fluid_drag",), n_harmonics=3, smoothing=1e-3)
    rows = run_batch(traces[:1], out_dir=tmp_path / "s", progress=False, **kw)
    res = fit(load_trace(traces[0]), **kw)
    assert rows[0].ok and res.params["control"] == "smooth" and res.params["n_harmonics"] == 3
    assert rows[0].K_mean == pytest.approx(res.K_mean, rel=1e-12)
    table = read_summary(tmp_path / "s" / SUMMARY_NAME)[0]
    assert table["control"] == "smooth M=3" and table["effects"] == "fluid_drag"
    cells = dict(c.split("=") for c in table["effect_coefficients"].split(";"))
    assert set(cells) == {f"fluid_drag.{k}" for k in res.effects["fluid_drag"]}
    for k, v in res.effects["fluid_drag"].items():
        assert float(cells[f"fluid_drag.{k}"]) == pytest.approx(v, rel=1e-5)
    weak = run_batch(traces[:1], out_dir=tmp_path / "w", n_intervals=10, progress=False)
    strong = run_batch(traces[:1], out_dir=tmp_path / "f", n_intervals=10, functional="strong",
                       progress=False)
    assert weak[0].residual_rms_rel != strong[0].residual_rms_rel
    assert read_summary(tmp_path / "w" / SUMMARY_NAME)[0]["effect_coefficients"] == ""
    assert read_summary(tmp_path / "w" / SUMMARY_NAME)[0]["control"] == "free"
    wave = run_batch(traces[:1], out_dir=tmp_path / "c", n_intervals=10, control="smooth",
                     c_harmonics=1, progress=False)
    assert wave[0].control == "smooth M=2 M_c=1"

    hand = tmp_path / "hand.csv"  # frame numbers: in seconds only with --fps
    hand_trace(n_frames=20, seed=4).write(hand)
    row = run_batch([hand], out_dir=tmp_path / "h", fps=1000.0, progress=False)[0]
    assert row.time_unit == "s" and "units_assumed" not in row.problems
    assert row.period_s == pytest.approx(0.052, rel=0.05)


@pytest.mark.parametrize("bad, words", [
    ({"control": "stiff"}, "unknown control law 'stiff'"),
    ({"effects": ("nope",)}, "unknown effect 'nope'"),
    ({"control": "smooth", "c_harmonics": 1, "effects": ("fluid_drag",)}, "without effects"),
    ({"c_harmonics": 1}, "belong to the smooth law"),
    ({"control": "smooth", "n_harmonics": 0}, "harmonics M"),
    ({"functional": "both"}, "unknown functional 'both'"),
    ({"fps": -1.0}, "fps"),
    ({"time_unit": "h"}, "time_unit"),
    ({"length_policy": "crop"}, "length_policy"),
    ({"smoothing": -1.0}, "smoothing"),
])
def test_batch_refuses_a_bad_option_before_any_work(traces, tmp_path, bad, words):
    with pytest.raises(CiliaInputError, match=words):
        run_batch(traces, out_dir=tmp_path / "out", progress=False, **bad)
    assert not (tmp_path / "out").exists(), "nothing was started"


def test_cli_batch_fit_options(traces, tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["batch", str(traces[0]), "--out", str(out), "-L", "10", "--control", "smooth",
               "--harmonics", "3", "--effects", "fluid_drag", "--functional", "strong"])
    assert rc == 0, capsys.readouterr()
    table = read_summary(out / SUMMARY_NAME)[0]
    assert table["control"] == "smooth M=3" and "fluid_drag.xi_n=" in table["effect_coefficients"]
    assert main(["batch", str(traces[0]), "--out", str(tmp_path / "x"), "--effects", "nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown effect 'nope'" in err and "Traceback" not in err
    for command in ("fit", "batch"):  # the free law has no M: refused, not silently ignored
        argv = [command, str(traces[0]), "--harmonics", "3"] + (["--out", str(tmp_path / "y")]
                                                                  if command == "batch" else [])
        assert main(argv) == 2
        assert "--harmonics is the smooth law's M" in capsys.readouterr().err
