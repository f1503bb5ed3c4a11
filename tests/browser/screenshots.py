"""Screenshots of the live ground page for docs/ground_station.md: `python -m tests.browser.screenshots OUT_DIR`.

A ground station fed a synthetic mission (tests/synthetic_downlink.py) on a 2 s window: live, during
a link outage, and after the operator acknowledged an alarm. Needs chromium and playwright.
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from tests.browser.rig import GroundPageRig, chromium_path
from tests.synthetic_downlink import RoverStory


def small_png(path: Path) -> None:
    """Quantise to a 64-colour palette: the page is flat colours, the file a fraction of the size."""
    from PIL import Image

    with Image.open(path) as im:
        im.convert("RGB").quantize(colors=64).save(path, optimize=True)


def mission(rig: GroundPageRig, s: RoverStory) -> None:
    s.heartbeats(ready={"jamming_detector": False})
    s.calibration()
    s.force()
    rig.send(s.close())
    s.heartbeats()
    s.explore(7)
    s.rake_command(3, start=(0.03, 0.21), goal=(0.45, 0.21))
    s.force(rake_id=3)
    rig.send(s.close())
    for k in range(4):
        s.heartbeats()
        s.detector(3, z=0.3 + 0.5 * k * (k % 2))
        s.force(rake_id=3, n=60, base=2.0 + 0.2 * k, spike=2.5 if k == 3 else 0.0)
        if k < 3:
            rig.send(s.close())
        else:
            s.advance()
    s.jamming_stop(3, xy=(0.27, 0.21))
    s.map(slides=3)
    s.explore_status(7, "running", 3)
    rig.send(s.close())
    s.heartbeats()
    s.rake_command(4, start=(0.05, 0.35), goal=(0.45, 0.35))
    s.arm_fault(4)
    s.force(rake_id=4)
    rig.send(s.close())


def main(out: str) -> int:
    from playwright.sync_api import sync_playwright

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="grains-shots-") as tmp, GroundPageRig(Path(tmp), delay_s=1.0) as rig, \
            sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox", "--disable-gpu"])
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        page.goto(rig.url)
        s = RoverStory(window_s=2.0, t0_s=412.0, epoch="screenshots")
        mission(rig, s)
        page.wait_for_selector('#alarms tr[data-kind="arm fault"]', timeout=15000)
        page.wait_for_selector("#map[data-drawn=yes]", timeout=15000)
        page.screenshot(path=str(out_dir / "ground_live.png"), full_page=True)
        page.wait_for_selector("#link.down", timeout=30000)
        page.screenshot(path=str(out_dir / "ground_outage.png"), full_page=True)
        s.heartbeats(skip=("explorer",))
        s.map(slides=6)
        s.explore_status(7, "running", 6)
        rig.send(s.close())
        page.wait_for_selector("#gaptable tr:has-text('rover/explorer/map')", timeout=15000)
        page.fill("#operator", "ana")
        for kind in ("arm fault", "jamming alarm"):
            page.locator(f'#alarms tr[data-kind="{kind}"] button.ack').first.click()
            page.wait_for_selector(f'#alarms tr[data-kind="{kind}"][data-acked=yes]', timeout=15000)
        page.screenshot(path=str(out_dir / "ground_acked.png"), full_page=True)
        browser.close()
    for name in ("ground_live.png", "ground_outage.png", "ground_acked.png"):
        small_png(out_dir / name)
        print(out_dir / name, (out_dir / name).stat().st_size, "bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "docs/img"))
