"""End-to-end: the real app in Debian's chromium, driven like a student would."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from make_traces import write_frames

from .conftest import RANK_TIMEOUT_MS, AppPage, artifacts_dir

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "sample_data" / "ciliary_beat.csv"


def angle_table(path: Path, n_rods: int = 8) -> Path:
    """A good upload: the sample beat rewritten as an angle table with fewer rods."""
    from cilia_core.chain import resample_chain
    from cilia_core.formats import load_trace

    trace = load_trace(SAMPLE)
    phi = resample_chain(trace.phi, n_rods)
    head = ",".join(["time", *[f"phi_{i + 1}" for i in range(n_rods)]])
    rows = [",".join(f"{v:.9g}" for v in (t, *p)) for t, p in zip(trace.time, phi, strict=True)]
    path.write_text(head + "\n" + "\n".join(rows) + "\n")
    return path


def test_opens_with_sample_fitted(app_page: AppPage):
    status = app_page.status()
    assert "ciliary_beat.csv" in status and "N=10 L=40" in status  # L = 50 capped at the 40 frames per beat
    assert app_page.page.locator("canvas").count() >= 1
    app_page.page.wait_for_timeout(1500)  # let swiftshader draw the scene
    app_page.shot("01-start")
    app_page.tab("Lines")
    app_page.plot("Rod 1: measured vs simulated").wait_for()
    app_page.plot("Stiffness waves").scroll_into_view_if_needed()
    app_page.shot("02-plots")
    app_page.tab("Help")
    assert app_page.page.get_by_text("L, intervals.").first.is_visible()


def test_slider_refits_and_plots_change(app_page: AppPage):
    app_page.tab("Lines")
    lines = app_page.plot("Stiffness waves")
    lines.scroll_into_view_if_needed()
    before = lines.screenshot()
    app_page.tab("Model")
    app_page.set_number("L intervals", 20)
    status = app_page.wait_fit(contains="L=20")
    assert "N=10 L=20" in status
    lines.scroll_into_view_if_needed()
    app_page.page.wait_for_timeout(800)
    assert lines.screenshot() != before, "the stiffness plot must redraw after a refit"
    app_page.shot("03-after-L20")

    # The phase slider moves the chains without refitting.
    app_page.tab("Beat")
    track = app_page.row("Phase").locator(".mantine-Slider-root")
    bbox = track.bounding_box()
    assert bbox is not None
    before_scene = app_page.page.locator("canvas").first.screenshot()
    app_page.page.mouse.click(bbox["x"] + 0.4 * bbox["width"], bbox["y"] + bbox["height"] / 2)
    box = app_page.row("Phase").locator("input.mantine-NumberInput-input")
    app_page.page.wait_for_function("el => parseFloat(el.value) > 0.2", arg=box.element_handle(), timeout=10_000)
    app_page.page.wait_for_timeout(1000)
    assert app_page.page.locator("canvas").first.screenshot() != before_scene
    assert "refitting" not in app_page.status()

    app_page.tab("History")
    table = app_page.page.get_by_text("L 40→20")
    table.first.wait_for()


def test_upload_bad_then_good(app_page: AppPage, tmp_path: Path):
    app_page.tab("Data")
    upload = app_page.page.locator("input[type=file]").first
    bad = tmp_path / "garbage.csv"
    bad.write_text("this is,not\na trace,at all\n")
    upload.set_input_files(str(bad))
    app_page.notification("Could not read garbage.csv").wait_for(timeout=20_000)
    app_page.shot("04-bad-upload")
    assert "ciliary_beat.csv" in app_page.status()

    good = angle_table(tmp_path / "my_beat.csv", n_rods=8)
    upload.set_input_files(str(good))
    status = app_page.wait_fit(contains="my_beat.csv")
    assert "N=8" in status
    app_page.page.get_by_text(re.compile("my_beat.csv.*8 rods")).first.wait_for()
    app_page.page.wait_for_timeout(800)
    app_page.shot("05-good-upload")


def test_downloads(app_page: AppPage):
    app_page.tab("Data")
    page = app_page.page
    with page.expect_download(timeout=30_000) as info:
        page.get_by_role("button", name="Download fit (JSON)").click()
    data = json.loads(Path(info.value.path()).read_text())
    assert len(data["K"]) == 10 and "c" in data
    with page.expect_download(timeout=30_000) as info:
        page.get_by_role("button", name="Download fit (CSV)").click()
    assert "\nquantity,rod,phase,value\n" in Path(info.value.path()).read_text()
    with page.expect_download(timeout=60_000) as info:
        page.get_by_role("button", name="Export animation (HTML)").click()
    html = artifacts_dir() / info.value.suggested_filename
    info.value.save_as(html)
    assert "__VISER_EMBED_DATA__" in html.read_text()

    # The export is standalone: it plays from file:// with no server behind it.
    offline = page.context.new_page()
    offline.goto(html.as_uri())
    offline.locator("canvas").first.wait_for(timeout=20_000)
    offline.wait_for_timeout(4000)
    offline.screenshot(path=str(artifacts_dir() / "06-exported-html.png"))
    offline.close()


def test_two_tabs_are_isolated(browser, app_url, tmp_path: Path):
    ctx_a = browser.new_context(viewport={"width": 1280, "height": 860})
    ctx_b = browser.new_context(viewport={"width": 1280, "height": 860})
    try:
        a = AppPage(ctx_a.new_page(), app_url).open()
        b = AppPage(ctx_b.new_page(), app_url).open()
        a.tab("Data")
        a.page.locator("input[type=file]").first.set_input_files(str(angle_table(tmp_path / "student_a.csv", n_rods=6)))
        assert "N=6" in a.wait_fit(contains="student_a.csv")
        b.tab("Model")
        b.set_number("L intervals", 30)
        assert "ciliary_beat.csv" in b.wait_fit(contains="L=30")
        # Neither change reached the other tab.
        assert "student_a.csv" in a.status() and "L=40" in a.status()
        b.tab("Data")
        assert b.page.get_by_text("student_a.csv").count() == 0
        a.shot("07-tab-a")
        b.shot("08-tab-b")
    finally:
        ctx_a.close()
        ctx_b.close()




def test_add_effect_makes_error_fall(app_page: AppPage, tmp_path: Path):
    """On hidden_3, quadratic damping ranks first and significant; adding it lowers the held-out
    error (issue 4); a new trace then clears the ranking and its Add buttons (issue 14)."""
    page = app_page.page
    add = app_page.rank(ROOT / "sample_data" / "hidden_3.csv")
    page.get_by_text(re.compile(r"Control law: .+ \(lowest IC of \d+ laws scored\)")).first.wait_for()
    ranking = page.locator("table", has=page.locator("th", has_text="confounded with"))
    first = ranking.locator("tbody tr").first.locator("td").all_inner_texts()
    assert first[0] == "quadratic_damping" and first[1] == "effect" and first[8] == "yes", first
    assert first[7] == "–", "an uncalibrated ranking (Calibrate off) shows no p-value"
    assert re.fullmatch(r"b2=[0-9.]+±[0-9.e+-]+", first[11]), first  # its size, with a ±
    page.get_by_text(re.compile("Verdicts: UNCALIBRATED")).first.wait_for()
    # why each effect is (or is not) significant, below the table, the best one first
    page.get_by_text("Why (not) significant:").first.wait_for()
    page.get_by_text(re.compile(r"quadratic_damping: passes the screen \(uncalibrated: no p-value\): "
                                r"ΔIC −[0-9.]+ ≤ −10")).first.wait_for()
    assert add.inner_text().strip() == "Add quadratic_damping", "the first Add button is the best effect's"
    kinds = ranking.locator("tbody tr td:nth-child(2)").all_inner_texts()
    n_effects = sum(k == "effect" for k in kinds)
    assert page.get_by_role("button", name=re.compile("^Add ")).count() == n_effects, "no Add button for a law"
    history = page.locator("table", has=page.locator("th", has_text="parameters"))
    assert history.locator("tbody tr").count() == 1
    app_page.shot("09-ranking")
    add.click()
    page.wait_for_function(
        "() => [...document.querySelectorAll('table')].some(t => t.innerText.includes("
        "'parameters') && t.querySelectorAll('tbody tr').length >= 2)",
        timeout=RANK_TIMEOUT_MS,
    )
    errors = [float(x) for x in history.locator("tbody tr td:nth-child(3)").all_inner_texts()]
    assert errors[-1] < errors[0], f"error history must fall: {errors}"
    history.scroll_into_view_if_needed()
    app_page.shot("10-effect-added")
    # ------------------------------------------- issue 14: a new trace clears the ranking
    app_page.tab("Data")
    page.locator("input[type=file]").first.set_input_files(str(angle_table(tmp_path / "next_beat.csv", n_rods=8)))
    app_page.wait_fit(contains="next_beat.csv")
    app_page.tab("Effects")
    page.wait_for_timeout(1000)
    assert page.get_by_role("button", name=re.compile("^Add ")).count() == 0, "no Add button of the old trace"
    page.get_by_text("previous ranking was for another trace").first.wait_for(timeout=10_000)
    app_page.shot("11-ranking-cleared")


def test_what_the_best_explains_reads_explained_by(app_page: AppPage):
    """On hidden_6 (the paper's law + fluid drag) quadratic damping passes the test alone,
    but not with the best drag in the model: the table and its *why* say so (the stepwise
    test, docs/model.md §5 item 10)."""
    page = app_page.page
    app_page.rank(ROOT / "sample_data" / "hidden_6.csv")
    ranking = page.locator("table", has=page.locator("th", has_text="confounded with"))
    row = ranking.locator("tbody tr", has=page.locator("td", has_text="quadratic_damping")).first
    cells = row.locator("td").all_inner_texts()
    assert re.fullmatch(r"no \(explained by (wall|fluid)_drag\)", cells[8]), cells
    page.get_by_text(re.compile(r"quadratic_damping: not significant beyond (wall|fluid)_drag: with "
                                r"(wall|fluid)_drag in the model")).first.wait_for()


def test_refined_ranking_says_so_and_add_keeps_it(app_page: AppPage, tmp_path: Path):
    """Refine runs > 0 reaches the diagnosis (issue 10): the ranking says its controls were
    refined, with how many runs, and an added effect's re-ranking is refined the same way.
    The *Law ladder* chosen (smooth only) and the *Functional* (per-family: the smooth laws
    pointwise) reach it too, and the table says so."""
    page = app_page.page
    app_page.tab("Data")
    # 3 rods and the smooth ladder, for the test's budget: with every law it took 150 s
    # with 4 rods, 88–147 s with 3; the whole ladder is test_add_effect_makes_error_fall's
    page.locator("input[type=file]").first.set_input_files(str(angle_table(tmp_path / "three_rods.csv", n_rods=3)))
    app_page.wait_fit(contains="three_rods.csv")
    app_page.tab("Effects")
    app_page.row("Law ladder").locator("input, select").first.click()
    page.get_by_role("option", name="smooth").click()
    app_page.row("Functional").locator("input, select").first.click()
    page.get_by_role("option", name="per-family").click()
    app_page.set_number("Refine runs (0 = off)", 2)  # 2 runs: the test's budget, not a useful setting
    page.get_by_role("button", name="Rank effects").click()
    add = page.get_by_role("button", name=re.compile("^Add ")).first
    add.wait_for(timeout=RANK_TIMEOUT_MS)
    chosen = re.compile(r"Control law: smooth M=\d \(lowest IC of the smooth \d+ laws scored\)")
    page.get_by_text(chosen).first.wait_for()
    page.get_by_text(re.compile(r"identified pointwise \(per-family functional")).first.wait_for()
    page.get_by_text(re.compile(r"Controls: refined by output error .*at most 2 runs each")).first.wait_for()
    page.get_by_text(re.compile(r"each control refined by output error .*at most 2 training runs")).first.wait_for()
    app_page.shot("09b-refined-ranking")
    history = page.locator("table", has=page.locator("th", has_text="parameters"))
    assert history.locator("tbody tr").count() == 1
    app_page.set_number("Refine runs (0 = off)", 0)  # the added effect keeps the diagnosis's own refinement
    add.click()
    page.wait_for_function(
        "() => [...document.querySelectorAll('table')].some(t => t.innerText.includes("
        "'parameters') && t.querySelectorAll('tbody tr').length >= 2)",
        timeout=RANK_TIMEOUT_MS,
    )
    page.get_by_text(re.compile(r"Controls: refined by output error .*at most 2 runs each")).first.wait_for()
    assert page.get_by_text("the inverse method's, not refined").count() == 0


# ------------------------------------------- issue 14: one test per defect found
def test_bad_value_is_rejected_and_the_app_recovers(app_page: AppPage):
    app_page.tab("Model")
    app_page.set_number("b damping", -5)
    app_page.page.wait_for_timeout(2000)
    app_page.set_number("L intervals", 30)  # a later change works (it failed with "got 0.0")
    assert "L=30" in app_page.wait_fit(contains="L=30")
    assert "b=5000" in app_page.status()
    assert app_page.number_value("b damping") == "5000", "the box is back at the last valid value"
    app_page.notification("Value rejected").wait_for(timeout=5_000)


def test_fps_change_rereads_the_current_file(app_page: AppPage, tmp_path: Path):
    app_page.tab("Data")
    app_page.set_number("fps (0 = file)", 300)
    app_page.page.locator("input[type=file]").first.set_input_files(str(write_frames(tmp_path / "frames.csv")))
    app_page.wait_fit(contains="frames.csv")
    page = app_page.page
    page.get_by_text(re.compile("300 fps")).first.wait_for()
    app_page.set_number("fps (0 = file)", 600)  # no new upload
    page.get_by_text(re.compile("600 fps")).first.wait_for(timeout=30_000)
    page.get_by_text("period 20 ms").first.wait_for(timeout=10_000)


def test_figures_have_axes_colour_bars_and_legends(app_page: AppPage):
    app_page.tab("Maps")
    for title in ("Stiffness c_i(t)", "Equilibrium angle", "Force residual", "Angle error"):
        fig = app_page.plot(title)
        fig.wait_for(timeout=20_000)
        fig.scroll_into_view_if_needed()
        assert "phase" in fig.locator(".xtitle").text_content()
        assert "rod" in fig.locator(".ytitle").text_content()
        assert fig.locator(".colorbar").count() == 1, f"{title} needs a colour bar"
        assert fig.locator(".cbtitle").first.text_content().strip(), f"{title}: the colour bar names its quantity"
    app_page.shot("12-maps")
    app_page.tab("Lines")
    waves = app_page.plot("Stiffness waves")
    waves.scroll_into_view_if_needed()
    assert "log" in waves.locator(".ytitle").text_content()
    assert waves.locator(".legend .traces").count() >= 2
    app_page.shot("13-lines")


def test_phase_in_the_figures_moves_the_3d_chain(app_page: AppPage):
    page = app_page.page
    page.wait_for_timeout(1500)
    before = page.locator("canvas").first.screenshot()
    app_page.tab("Maps")
    cursor = app_page.plot("Stiffness c_i(t)").locator(".shapelayer path").first
    x0 = cursor.get_attribute("d")
    app_page.set_number("Phase (3D view)", 0.5)
    # Plotly redraws its shapes, so the cursor is looked up afresh each time.
    page.wait_for_function(
        "d => { const p = [...document.querySelectorAll('.js-plotly-plot')].find(p => "
        "(p.querySelector('.gtitle') || {}).textContent?.includes('Stiffness c_i(t)'));"
        " const c = p && p.querySelector('.shapelayer path'); return c && c.getAttribute('d') !== d; }",
        arg=x0,
        timeout=20_000,
    )
    page.wait_for_timeout(1200)
    assert page.locator("canvas").first.screenshot() != before, "the 3D chain moved to the new phase"
    app_page.tab("Beat")
    assert float(app_page.number_value("Phase")) == pytest.approx(0.5)

    # Clicking a cell of a map sets the phase to that cell's (interval midpoint, L = 50).
    app_page.tab("Maps")
    area = app_page.plot("Stiffness c_i(t)").locator(".nsewdrag").first
    area.scroll_into_view_if_needed()
    box = area.bounding_box()
    assert box is not None
    page.wait_for_timeout(1000)  # the click hook attaches within a second
    page.mouse.click(box["x"] + 0.75 * box["width"], box["y"] + 0.5 * box["height"])
    phase = app_page.row("Phase (3D view)").locator("input.mantine-NumberInput-input").first
    page.wait_for_function("el => Math.abs(parseFloat(el.value) - 0.75) < 0.03", arg=phase.element_handle(),
                           timeout=10_000)
    app_page.tab("Beat")
    page.wait_for_function(
        "el => Math.abs(parseFloat(el.value) - 0.75) < 0.03",
        arg=app_page.row("Phase").locator("input.mantine-NumberInput-input").first.element_handle(),
        timeout=10_000,
    )


def test_teacher_hidden_effect_preset_and_screenshots(app_page: AppPage):
    page = app_page.page
    for name in ("Beat", "Model", "Data", "Help", "Lines", "History"):
        app_page.tab(name)
        app_page.shot(f"tab-{name.lower()}")
    app_page.tab("Teach")
    page.get_by_role("button", name="4 · Hidden-effect exercise").click()
    app_page.wait_fit(contains="hidden_1.csv")
    assert "law smooth M=2" in app_page.status()
    app_page.tab("Model")  # the smooth law's M, typed as a user would
    app_page.set_number("M harmonics (smooth)", 4)
    assert "law smooth M=4" in app_page.wait_fit(contains="M=4")
    app_page.tab("Teach")
    page.get_by_role("button", name="Reveal the answer").click()
    page.get_by_text(re.compile("hidden effect of hidden_1 is fluid_drag")).first.wait_for()
    page.get_by_role("checkbox", name="Large fonts").check()
    page.wait_for_timeout(800)
    app_page.shot("tab-teach")
    app_page.tab("Effects")
    app_page.shot("tab-effects")
    app_page.tab("Maps")
    app_page.shot("tab-maps")


def test_context_on_screen_follows_the_trace(app_page: AppPage, tmp_path: Path):
    """Status with C, effects, period and confidence; rods, history and names follow a new trace."""
    page = app_page.page
    status = app_page.status()
    assert "C=∞" in status and "effects: none" in status
    page.get_by_text(re.compile(r"period 40 ms \(autocorrelation, confidence \d")).first.wait_for()
    app_page.tab("Data")
    page.locator("input[type=file]").first.set_input_files(str(angle_table(tmp_path / "eight.csv", n_rods=8)))
    app_page.wait_fit(contains="eight.csv")
    text = page.locator("body").inner_text()
    assert "cilia-upload" not in text and "/tmp" not in text, "file names only, no server paths"
    app_page.tab("Lines")
    waves = app_page.plot("Stiffness waves")
    waves.scroll_into_view_if_needed()
    legend = waves.locator(".legend").text_content()
    assert "rod 8" in legend and "rod 20" not in legend, "rods for c(t) follow the 8-rod trace"
    app_page.tab("History")
    history = page.locator("table", has=page.locator("th", has_text="rel. residual"))
    assert history.locator("tbody tr").count() == 1, "the history of the new trace starts afresh"
    app_page.tab("Beat")
    row = app_page.row("Colour rods")
    row.locator("input, select").first.click()
    page.get_by_role("option", name="K_i (whole beat)").click()
    page.get_by_text("log10 K_i, simulated rods").first.wait_for(timeout=10_000)
    app_page.shot("14-colour-by-K")


def test_ranking_shows_progress_and_can_be_cancelled(app_page: AppPage):
    page = app_page.page
    app_page.tab("Effects")
    page.get_by_role("button", name="Rank effects").click()
    cancel = page.get_by_role("button", name="Cancel ranking")
    cancel.wait_for(timeout=10_000)
    # The core's own progress: what it has finished, the time spent and left.
    page.get_by_text(re.compile(r"(smoothed \d+ folds|control law |effect ).* · \d+ s · ")).first.wait_for(
        timeout=60_000)
    page.locator(".mantine-Progress-root").first.wait_for(timeout=5_000)
    app_page.shot("15-ranking-progress")
    cancel.click()
    page.get_by_text("Ranking cancelled.").first.wait_for(timeout=3_000)
    assert page.get_by_role("button", name="Rank effects").is_enabled(), "the button is back at once"
    app_page.tab("Model")
    app_page.set_number("L intervals", 30)  # the rest of the app works meanwhile
    assert "L=30" in app_page.wait_fit(contains="L=30")
    app_page.tab("Effects")
    page.wait_for_timeout(500)
    assert page.get_by_role("button", name=re.compile("^Add ")).count() == 0, "a cancelled ranking is dropped"
