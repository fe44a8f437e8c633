"""The README's screenshot of `zenloc view`: a service on loopback, the Intel log replayed into
it, the page open in headless Chromium (Selenium, /usr/bin/chromedriver), saved as a PNG.

    .venv/bin/python benchmarks/view_screenshot.py [--seconds N] [--out docs/view.png]

Without --seconds the whole log is replayed (as fast as the service takes it, ~3 min here).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
LOG = ROOT.parent / "shared" / "data" / "carmen" / "intel.clf.bz2"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=None, help="replay only the log's first N seconds")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "view.png")
    ap.add_argument("--log", type=Path, default=LOG)
    args = ap.parse_args()

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    from client.session import ZenohSettings, loopback_pair, open_session
    from formats.carmen import read_carmen
    from service.replay import replay_carmen
    from service.server import ZenlocService
    from service.view.app import ViewProcess
    from service.view.config import SourceConfig, ViewConfig

    log = read_carmen(args.log, max_seconds=args.seconds)
    service_settings, robot_settings = loopback_pair()
    cfg = ViewConfig(source=SourceConfig(zenoh=ZenohSettings(connect=list(service_settings.listen))), port=0,
                     foxglove_port=None)
    opts = webdriver.ChromeOptions()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1440,900"):
        opts.add_argument(a)
    with ZenlocService(service_settings) as service, open_session(robot_settings) as session, \
            ViewProcess(cfg) as view:
        driver = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)
        try:
            driver.get(view.url)
            t0 = time.monotonic()
            res = replay_carmen(session, "intel", log, window=8, timeout=120)
            print(f"replayed {res.scans_acked} scans in {time.monotonic() - t0:.0f} s")
            service.wait_idle(30)
            rev = service.robot("intel").revision
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                held = view.state.robots["intel"].map
                shown = driver.find_element("id", "map").get_attribute("data-map-revision")
                if held is not None and held.revision >= rev and int(shown or -1) >= held.revision:
                    break
                time.sleep(0.5)
            time.sleep(2.5)  # a status poll after the last scan, and a frame
            args.out.write_bytes(driver.get_screenshot_as_png())
            print(f"wrote {args.out} (map revision {rev})")
        finally:
            driver.quit()


if __name__ == "__main__":
    main()
