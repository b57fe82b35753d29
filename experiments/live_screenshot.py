"""The browser view's picture in docs/: ``python -m experiments.live_screenshot [OUT.png]``.

Runs ``lpguide live`` on the twin's default scenario at 4 frames/s with the browser view, waits
until it guides (safe regions drawn), and takes a screenshot of the page in headless Chromium
(Debian's chromium + chromium-driver, driven by Selenium).
"""

from __future__ import annotations

import json
import shutil
import sys
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> int:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    from lpguide.config import PipelineConfig
    from lpguide.live.app import run_session
    from lpguide.paths import SCENARIOS_DIR
    from sim.scenario import load_scenario
    from sim.session import build_sim_run

    out = Path(argv[0]) if argv else ROOT / "docs" / "live_browser.png"
    run = build_sim_run(load_scenario(SCENARIOS_DIR / "default.yaml"), show_progress=False)
    import tempfile

    from lpguide.pipeline import load_mri
    from sim.session import export_planning

    tmp = tempfile.TemporaryDirectory()
    export_planning(run, Path(tmp.name) / "phantom", Path(tmp.name) / "truth")
    cfg = PipelineConfig()
    mri = load_mri(Path(tmp.name) / "phantom", cfg.mri_contrast)
    stop, port = threading.Event(), 8765
    t = threading.Thread(target=run_session, args=(run.frames, run.poses, dict(run.session), lambda: mri),
                         kwargs=dict(config=cfg, speed=8.0, protocol=run.session["protocol"], auto_accept=True,
                                     http_port=port, stop=stop), daemon=True)
    t.start()
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        try:
            s = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/status.json", timeout=1).read())
            if s["shown"] == "valid":
                break
        except OSError:
            pass
        time.sleep(0.2)
    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium")
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
              "--disable-component-update", "--disable-sync", "--no-first-run", "--window-size=1320,1000"):
        opts.add_argument(a)
    b = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)
    try:
        b.get(f"http://127.0.0.1:{port}/")
        for _ in range(100):  # until the page shows a guided frame
            if b.find_element("id", "status").text == "valid":
                break
            time.sleep(0.05)
        time.sleep(0.3)
        b.save_screenshot(str(out))
    finally:
        b.quit()
        stop.set()
        t.join(10)
        tmp.cleanup()
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
