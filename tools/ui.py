"""`reloc ui-shot`: the /ui page in a real headless browser (Debian's Chromium, driven by
Playwright): load it, pick a sample frame, localise it, wait for the answer drawn over the
frame, and save a screenshot (the README's picture). The browser test runs the same steps.

    reloc ui-shot --url http://127.0.0.1:8000 --out docs/ui.png
    reloc ui-shot --out docs/ui.png          # starts `reloc serve` with the sample scene itself
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tools.bench.common import ServerProcess

CHROMIUM = ("/usr/bin/chromium", "/usr/bin/chromium-browser")


@dataclass
class PageResult:
    """status: the answer's status as the page shows it; text: the page's answer line;
    scenes: the scene ids its table lists; overlay_share: share of the canvas' pixels the
    mesh overlay changed; mesh_vertices: what the 3D view says it loaded."""

    status: str
    text: str
    scenes: list[str]
    overlay_share: float
    view_status: str


def chromium() -> str:
    for path in CHROMIUM:
        if os.path.exists(path):
            return path
    found = shutil.which("chromium")
    if found:
        return found
    raise RuntimeError("no Chromium: make setup installs Debian's chromium package")


def drive(url: str, screenshot: str | None = None, timeout_s: float = 120.0) -> PageResult:
    """The page's steps in headless Chromium; its result (and a screenshot when asked)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium(), headless=True,
                                     args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                                           "--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 900})
            page.set_default_timeout(timeout_s * 1000)
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{url}/ui")
            page.wait_for_selector("#scenes tr[data-scene='sample']")
            page.wait_for_function("document.querySelectorAll('#sample option').length > 0")
            page.click("#use-sample")
            page.wait_for_function("document.getElementById('result').textContent.includes('press localise')")
            before = page.evaluate(_CANVAS_PIXELS)
            page.click("#localize")
            page.wait_for_function("document.getElementById('overlay').dataset.overlay === 'drawn' || "
                                   "['failed'].includes(document.getElementById('result').dataset.status)")
            after = page.evaluate(_CANVAS_PIXELS)
            page.wait_for_function("document.getElementById('view-status').textContent.includes('vertices')")
            time.sleep(0.5)   # a few frames of the 3D view with the camera drawn
            if screenshot:
                page.screenshot(path=screenshot, full_page=True)
            changed = sum(1 for a, b in zip(before, after, strict=False) if abs(a - b) > 8) / max(len(after), 1)
            if errors:
                raise RuntimeError(f"the page raised: {errors}")
            return PageResult(page.get_attribute("#result", "data-status") or "",
                              page.inner_text("#result"),
                              page.eval_on_selector_all("#scenes tr[data-scene]", "rs => rs.map(r => r.dataset.scene)"),
                              changed, page.inner_text("#view-status"))
        finally:
            browser.close()


# the canvas' red channel, every 7th pixel: enough to tell whether the overlay was drawn
_CANVAS_PIXELS = """() => {
  const c = document.getElementById('overlay');
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  const out = [];
  for (let i = 0; i < d.length; i += 28) out.push(d[i]);
  return out;
}"""


def served(log: str) -> ServerProcess:
    """`reloc serve` on a free port with the sample scene, in memory (registered before it
    answers /readyz), for as long as it is entered."""
    from tools.bench.common import ServerProcess

    return ServerProcess({"RELOC_STORE": "memory", "RELOC_JOBS": "inline", "RELOC_SAMPLE_SCENE": "true"}, log)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", help="a running service (default: start one with the sample scene)")
    p.add_argument("--out", default="docs/ui.png", help="the screenshot to write")


def run(args: argparse.Namespace) -> int:
    if args.url:
        result = drive(args.url, args.out)
    else:
        log = os.path.join(tempfile.gettempdir(), "reloc-ui-shot.log")
        with served(log) as server:
            result = drive(server.url, args.out)
    print(f"{result.text}; overlay changed {100 * result.overlay_share:.0f} % of the frame; 3D view: "
          f"{result.view_status}; wrote {args.out}")
    return 0 if result.status in ("ok", "limited") else 1
