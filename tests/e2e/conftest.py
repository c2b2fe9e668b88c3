"""Playwright harness: the app in a subprocess on 127.0.0.1, Debian's chromium, headless.

Never downloads a browser: ``/usr/bin/chromium`` is launched directly (``.ci/run``
installs it with apt-get when missing). Screenshots go to ``test-artifacts/``.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--enable-unsafe-swiftshader",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
FIT_TIMEOUT_MS = 60_000
RANK_TIMEOUT_MS = 240_000  # a trajectory-space diagnosis of 8 rods: 20-120 s on 2 loaded cores



def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def app_url() -> Iterator[str]:
    """Start ``python -m app`` on a free loopback port; stop it by its PID afterwards."""
    port = free_port()
    log = open(artifacts_dir() / "e2e-server.log", "w")  # noqa: SIM115 -- closed below
    proc = subprocess.Popen(
        # The shipped sample at N=10 keeps every fit (and the suite) short on 2 cores.
        [sys.executable, "-m", "app", "--host", "127.0.0.1", "--port", str(port), "--rods", "10"],
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"app exited early, see {log.name}")
            try:
                urllib.request.urlopen(url, timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        yield url
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        log.close()


def artifacts_dir() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


@pytest.fixture(scope="session")
def browser() -> Iterator[object]:
    sync_api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} not installed (.ci/run installs it with apt-get)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


@pytest.fixture
def context(browser):
    ctx = browser.new_context(viewport={"width": 1280, "height": 860}, accept_downloads=True)
    yield ctx
    ctx.close()


class AppPage:
    """Helpers to drive the viser GUI by its labels."""

    def __init__(self, page, url: str) -> None:
        self.page = page
        self.url = url

    def open(self) -> AppPage:
        self.page.goto(self.url)
        self.wait_fit()
        return self

    def status(self) -> str:
        return self.page.get_by_text(re.compile(r"mean K = ")).first.inner_text()

    def wait_fit(self, *, contains: str | None = None) -> str:
        """Wait until the status line shows a finished fit (optionally with ``contains``)."""
        deadline = time.monotonic() + FIT_TIMEOUT_MS / 1000
        status = ""
        self.page.get_by_text(re.compile(r"mean K = ")).first.wait_for(timeout=FIT_TIMEOUT_MS)
        while time.monotonic() < deadline:
            status = self.status()
            if "refitting" not in status and (contains is None or contains in status):
                return status
            self.page.wait_for_timeout(150)
        raise AssertionError(f"fit did not finish; status: {status!r}")

    def rank(self, trace: Path):
        """Load ``trace``, wait for its fit, rank the effects; returns the first Add button."""
        self.tab("Data")
        self.page.locator("input[type=file]").first.set_input_files(str(trace))
        self.wait_fit(contains=trace.name)
        self.tab("Effects")
        self.page.get_by_role("button", name="Rank effects").click()
        add = self.page.get_by_role("button", name=re.compile("^Add ")).first
        add.wait_for(timeout=RANK_TIMEOUT_MS)
        return add

    def tab(self, name: str) -> None:
        self.page.get_by_role("tab", name=name).click()
        self.page.wait_for_timeout(300)

    def row(self, label: str):
        """The GUI row (label plus input) of a control."""
        return self.page.locator(f"label:text-is('{label}')").locator(
            "xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]"
        )

    def set_number(self, label: str, value: float) -> None:
        """Type into the number box of a slider or number input, as a user would."""
        box = self.row(label).locator("input.mantine-NumberInput-input").first
        box.click()
        box.fill(str(value))
        box.press("Enter")

    def plot(self, title: str):
        """The plotly figure with this title."""
        return self.page.locator(".js-plotly-plot", has=self.page.locator(".gtitle", has_text=title)).first

    def number_value(self, label: str) -> str:
        return self.row(label).locator("input.mantine-NumberInput-input").first.input_value()

    def shot(self, name: str) -> Path:
        path = artifacts_dir() / f"{name}.png"
        self.page.screenshot(path=str(path))
        return path

    def notification(self, text: str):
        return self.page.get_by_text(text).first


@pytest.fixture
def app_page(context, app_url) -> AppPage:
    return AppPage(context.new_page(), app_url).open()
