"""The security headers do not break viser's client in a real browser (issue 12)."""

from __future__ import annotations

import pytest

from .conftest import AppPage

pytestmark = pytest.mark.e2e


def test_csp_lets_the_client_work(context, app_url):
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if "Content Security Policy" in m.text else None)
    response = page.goto(app_url)
    assert response is not None and "frame-ancestors 'none'" in response.headers["content-security-policy"]
    AppPage(page, app_url).wait_fit()
    assert not errors, errors
