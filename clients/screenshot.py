"""A page in headless Chromium (Debian's `chromium`, driven by Playwright), screenshotted and
checked not to be blank: what the operator pages (Rerun's web viewer, Grafana, Prometheus) look
like.

Playwright's own browser download is never used: the system's chromium binary is launched, with
SwiftShader for WebGL, since the Rerun viewer draws with wgpu on a GL canvas.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CHROMIUM_NAMES: tuple[str, ...] = ("chromium", "chromium-browser", "google-chrome")
CHROMIUM_ARGS: tuple[str, ...] = ("--no-sandbox", "--use-angle=swiftshader",
                                  "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist")


class ScreenshotError(RuntimeError):
    """No browser, a page that did not load, or one that stayed blank."""


@dataclass(frozen=True)
class Shot:
    path: Path
    distinct_colours: int
    busy_fraction: float
    """Pixels that differ from the most common colour (the background)."""

    @property
    def blank(self) -> bool:
        return self.distinct_colours < 16 or self.busy_fraction < 0.02


def chromium_path() -> str | None:
    """$SKEPTIC_CHROMIUM, else the first chromium on PATH (scripts/install_operator.sh)."""
    env = os.environ.get("SKEPTIC_CHROMIUM")
    if env:
        return env
    return next((p for p in map(shutil.which, CHROMIUM_NAMES) if p), None)


def inspect_png(path: Path) -> Shot:
    """How much of a PNG is not background: the measure of blankness."""
    from PIL import Image

    with Image.open(path) as im:
        px = np.asarray(im.convert("RGB")).reshape(-1, 3)
    colours, counts = np.unique(px, axis=0, return_counts=True)
    background = colours[np.argmax(counts)]
    busy = float(np.mean(np.abs(px.astype(int) - background).sum(axis=1) > 24))
    return Shot(path=path, distinct_colours=len(colours), busy_fraction=busy)


def screenshot(url: str, out: Path, *, width: int = 1600, height: int = 1000,
               settle_s: float = 5.0, load_timeout_s: float = 90.0,
               wait_for_text: str | None = None) -> Shot:
    """Load url, wait until the page draws something (and `wait_for_text` shows, for DOM pages),
    let it settle, and write the PNG; raises ScreenshotError if it stays blank."""
    from playwright.sync_api import Error as PlaywrightError
    from playwright.sync_api import sync_playwright

    exe = chromium_path()
    if exe is None:
        raise ScreenshotError("no chromium on PATH (Debian: apt-get install chromium)")
    out.parent.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=list(CHROMIUM_ARGS))
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            try:
                page.goto(url, timeout=load_timeout_s * 1000)
                if wait_for_text is not None:
                    page.get_by_text(wait_for_text).first.wait_for(
                        timeout=load_timeout_s * 1000)
            except PlaywrightError as e:
                raise ScreenshotError(f"{url}: {e}") from e
            deadline = time.monotonic() + load_timeout_s
            while True:
                page.screenshot(path=str(out), timeout=load_timeout_s * 1000)
                shot = inspect_png(out)
                if not shot.blank or time.monotonic() > deadline:
                    break
                time.sleep(1.0)
            if shot.blank:
                raise ScreenshotError(f"{url} stayed blank for {load_timeout_s:g} s")
            time.sleep(settle_s)
            page.screenshot(path=str(out), timeout=load_timeout_s * 1000)
        finally:
            browser.close()
    return inspect_png(out)
