"""A real browser's view of ``python -m sparsecraft.view``: docs/images/viewer.png for the README.

    python experiments/viewer_screenshot.py RUN_DIR [--out docs/images/viewer.png]

Serves the run with the project's viewer, opens it in headless Chromium (Debian's ``chromium``,
driven by Playwright: ``pip install playwright``; no browser download, the system one is used), hides
the cue cloud, presses "Render this view" and saves a screenshot once the render is in the panel.
Exits 2 with one line when the browser or Playwright is missing.
"""

from __future__ import annotations

import argparse
import shutil
import socket
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Headless Chromium on a machine with no display and a closed network: software WebGL, and none of the
# background connections that a closed network refuses at every start.
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "images" / "viewer.png")
    parser.add_argument("--browser", default=shutil.which("chromium") or "/usr/bin/chromium")
    args = parser.parse_args()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        print("viewer_screenshot: error: Playwright is missing (pip install playwright)", file=sys.stderr)
        return 2
    if not Path(args.browser).is_file():
        print(
            f"viewer_screenshot: error: no browser at {args.browser} (apt install chromium)", file=sys.stderr
        )
        return 2

    from sparsecraft.view import open_run

    viewer = open_run(args.run_dir, "127.0.0.1", free_port(), 120, "cpu")
    try:
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(
                executable_path=args.browser, headless=True, args=CHROMIUM_FLAGS
            )
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(viewer.url)
            page.wait_for_selector("canvas", timeout=60_000)
            page.get_by_text("Cue cloud").click()  # hidden, so that the mesh shows
            page.get_by_text("Render this view").click()
            deadline = time.time() + 120
            while viewer.renders == 0 and time.time() < deadline:
                time.sleep(0.5)
            time.sleep(3)  # the panel image travels over the websocket after the render
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            browser.close()
    finally:
        viewer.close()
    print(f"{args.out}: {viewer.renders} render(s) served")
    return 0 if viewer.renders else 1


if __name__ == "__main__":
    sys.exit(main())
