"""A page in headless Chromium (Debian's `chromium`, driven by Playwright), screenshotted and
checked not to be blank: what the operator pages (Rerun's web viewer, Grafana, Prometheus) look
like.

    python -m clients.screenshot 'http://127.0.0.1:9091/graph?g0.expr=up&g0.tab=0' --out up.png

Playwright's own browser download is never used: the system's chromium binary is launched, with
SwiftShader for WebGL, since the Rerun viewer draws with wgpu on a GL canvas.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from collections.abc import Sequence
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
               wait_for_text: str | None = None, full_page: bool = False) -> Shot:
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
            page.screenshot(path=str(out), timeout=load_timeout_s * 1000, full_page=full_page)
        finally:
            browser.close()
    return inspect_png(out)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clients.screenshot", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("url")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=1000)
    p.add_argument("--settle", type=float, default=5.0, metavar="SECONDS",
                   help="wait this long after the page drew something (default %(default)s)")
    p.add_argument("--wait-for-text", default=None,
                   help="a text the page must show first (DOM pages)")
    p.add_argument("--full-page", action="store_true",
                   help="the whole scrollable page, not the viewport (a page that scrolls to "
                        "its focused input, like Prometheus's graph page)")
    a = p.parse_args(argv)
    try:
        shot = screenshot(a.url, a.out, width=a.width, height=a.height, settle_s=a.settle,
                          wait_for_text=a.wait_for_text, full_page=a.full_page)
    except ScreenshotError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {a.out} ({shot.distinct_colours} colours, {shot.busy_fraction:.1%} of the "
          "pixels off the background)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
