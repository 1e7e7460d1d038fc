"""Headless Chromium for the page's test and benchmark: Debian's ``chromium``, by Playwright.

No browser is downloaded (none can be here): Playwright drives the system's
``/usr/bin/chromium`` (``.ci/run`` installs it). :func:`chromium` yields a browser,
and :class:`RequestLog` records every URL a page asks for, so that a test can
check the page loads nothing from outside.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from playwright.sync_api import Browser, Page, Request, sync_playwright

CHROMIUM = Path(shutil.which("chromium") or "/usr/bin/chromium")
#: No GPU, sandbox or background traffic (updates, sync, first-run pages).
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def chromium_available() -> bool:
    """Return whether the system's Chromium is installed."""
    return CHROMIUM.exists()


@contextmanager
def chromium() -> Iterator[Browser]:
    """Yield a headless Chromium (the system's), closed at the end."""
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


class RequestLog:
    """Every URL a page requests, in order (attach before loading)."""

    def __init__(self, page: Page) -> None:
        self.urls: list[str] = []
        page.on("request", self._record)

    def _record(self, request: Request) -> None:
        self.urls.append(request.url)

    def outside(self, base_url: str) -> list[str]:
        """Return the URLs that are not under ``base_url`` (``blob:`` URLs of the page count in)."""
        own = (base_url.rstrip("/") + "/", f"blob:{base_url.rstrip('/')}/")
        return [url for url in self.urls if not url.startswith(own)]
