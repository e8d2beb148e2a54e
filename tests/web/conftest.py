"""Debian's chromium driven by Playwright (never a downloaded browser); the tests that need
it are skipped, with the reason, where it is missing."""

from __future__ import annotations

import os
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

CHROMIUM = Path(os.environ.get("GCS_CHROMIUM", "/usr/bin/chromium"))
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def artifacts() -> Path:
    """Where screenshots go: $GCS_TEST_ARTIFACTS, else test-artifacts/web in the checkout."""
    base = Path(os.environ.get("GCS_TEST_ARTIFACTS", REPO / "test-artifacts"))
    out = base / "web"
    out.mkdir(parents=True, exist_ok=True)
    return out


@pytest.fixture
async def browser() -> AsyncIterator[object]:
    try:
        from playwright.async_api import async_playwright
    except ImportError:
        pytest.skip("the playwright package is not installed (pip install -e '.[test]')")
    if not CHROMIUM.is_file():
        pytest.skip(f"no chromium at {CHROMIUM} (Debian: apt-get install chromium)")
    async with async_playwright() as p:
        # --no-sandbox: CI and these machines run the tests as root.
        b = await p.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
        try:
            yield b
        finally:
            await b.close()
