"""A screenshot of the live ground page (a tool for the demo's run folder, not used by the process).

Debian's chromium driven by playwright (the dev extra); either missing: no picture, and the reason.
"""
from __future__ import annotations

import shutil
from pathlib import Path


def screenshot(url: str, out: Path, *, wait_ms: int = 20_000) -> str:
    """Write a full-page PNG of `url` to `out`; returns "" or why there is none."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        return "chromium is not installed (apt-get install -y chromium)"
    try:
        from playwright.sync_api import Error, sync_playwright
    except ImportError:
        return "playwright is not installed (pip install -e '.[dev]')"
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--disable-gpu"])
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 1000})
                page.goto(url, timeout=wait_ms)
                try:        # a map drawn = the downlink's state has reached the page
                    page.wait_for_selector("#map[data-drawn=yes]", timeout=wait_ms)
                except Error:
                    pass
                page.screenshot(path=str(out), full_page=True)
            finally:
                browser.close()
    except Error as exc:
        return f"the page could not be captured: {str(exc).splitlines()[0]}"
    try:            # flat colours: a 64-colour palette keeps the picture a fraction of the size
        from PIL import Image
        with Image.open(out) as im:
            small = im.convert("RGB").quantize(colors=64)
        small.save(out, optimize=True)
    except (ImportError, OSError):
        pass
    return ""
