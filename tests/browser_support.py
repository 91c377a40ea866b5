"""What the browser test modules share: Debian's Chromium (never a downloaded browser), a live
dashboard on a free local port, and one page with its script errors collected."""

from __future__ import annotations

import shutil
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = shutil.which("chromium")
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install -y chromium)"
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def live_server(settings: Any, start_timeout_s: float = 60.0) -> Iterator[Any]:
    """The dashboard app for `settings` (an app.settings.Settings) served by uvicorn on a thread;
    yields the app (its `state.services` for the tests that look behind the page)."""
    import uvicorn

    from app.main import create_app

    app = create_app(settings)
    config = uvicorn.Config(
        app, host="127.0.0.1", port=settings.port, log_level="warning", lifespan="on"
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + start_timeout_s
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started, "the dashboard did not start"
    try:
        yield app
    finally:
        server.should_exit = True
        thread.join(10)


@contextmanager
def site_server(
    site: Any, tmp_path_factory: pytest.TempPathFactory, name: str, scene: bool = False
) -> Iterator[tuple[str, Any]]:
    """A live dashboard on `site`'s data and runs folders (a cache of its own, the 3D scene only
    when asked): yields its URL and its services."""
    from app.settings import Settings

    port = free_port()
    settings = Settings(
        data_dir=site.data,
        runs_dir=site.runs,
        port=port,
        viser_port=free_port() if scene else None,
        cache_dir=tmp_path_factory.mktemp(f"{name}_cache"),
    )
    with live_server(settings, start_timeout_s=20) as app:
        yield f"http://127.0.0.1:{port}/", app.state.services


@contextmanager
def browser_page(url: str, timeout_ms: int, width: int = 1600, height: int = 1000) -> Iterator[Any]:
    """A Chromium page on `url`, loaded (body[data-ready]); `page.errors` lists script errors."""
    from playwright import sync_api

    ARTIFACTS.mkdir(exist_ok=True)
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.set_default_timeout(timeout_ms)
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url)
            page.wait_for_selector("body[data-ready='1']")
            page.errors = errors
            yield page
        finally:
            browser.close()
