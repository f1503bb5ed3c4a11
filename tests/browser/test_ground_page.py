"""The ground station's live page in a real headless Chromium (Debian's, driven by playwright), against
a real ground_station process fed a synthetic downlink on its ground router: what an operator sees.
Waits are conditions with deadlines (playwright's wait_for_*), never fixed sleeps."""
import re

import pytest

from tests.browser.rig import GroundPageRig, chromium_path
from tests.helpers import wait_until
from tests.synthetic_downlink import RoverStory

pytestmark = pytest.mark.integration
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[dev]')")
CHROMIUM = chromium_path()
if CHROMIUM is None:
    pytest.skip("chromium is not installed (apt-get install -y chromium; deploy/test.sh does it when it can)",
                allow_module_level=True)
WAIT_MS = 15_000
LIGHT_DELAY_S = 1.0      # the station's light delay: a 2 Hz heartbeat is stale after 0.5 + 1.0 + 1.0 s grace


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    with GroundPageRig(tmp_path_factory.mktemp("ground_page"), delay_s=LIGHT_DELAY_S) as r:
        yield r


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()


@pytest.fixture
def page(browser, rig):
    p = browser.new_page(viewport={"width": 1400, "height": 1000})
    p.goto(rig.url)
    yield p
    p.close()


def story(name: str, **kw) -> RoverStory:
    return RoverStory(window_s=0.2, epoch=f"test-{name}", **kw)


def test_every_value_shows_its_rover_stamp_and_earth_received_time(rig, page):
    s = story("times", t0_s=200.0)
    s.heartbeats()
    s.force()
    rig.send(s.close())
    row = page.locator('#latest tr[data-key="rover/health/explorer"]')
    row.wait_for(timeout=WAIT_MS)
    cells = row.locator("td")
    assert cells.nth(2).inner_text() == "t=200.00 s"                          # rover stamp (its clock)
    assert re.fullmatch(r"\d\d:\d\d:\d\d\.\d{3} UTC", cells.nth(3).inner_text())  # earth-received
    page.locator('#latest tr[data-key="rover/ft/wrench"]').wait_for(timeout=WAIT_MS)


def test_a_value_turns_stale_after_its_period_plus_the_light_delay(rig, page):
    s = story("stale")
    row = page.locator('#latest tr[data-key="rover/health/logger"]')

    def fresh_shown():          # a fresh heartbeat until the page shows it fresh (bounded)
        s.heartbeats()
        rig.send(s.close())
        try:
            page.wait_for_selector('#latest tr[data-key="rover/health/logger"][data-stale="no"]', timeout=1000)
            return True
        except sync_api.TimeoutError:
            return False
    wait_until(fresh_shown, 30, what="a fresh logger heartbeat on the page")
    assert "fresh" in row.locator("td.fresh").inner_text()
    # nothing more arrives: stale after max(1/2 Hz, 0.2 s window) + 1.0 s light delay + 1.0 s grace
    page.wait_for_selector('#latest tr[data-key="rover/health/logger"][data-stale="yes"]', timeout=WAIT_MS)
    assert "STALE" in row.locator("td.fresh").inner_text() and "limit 2.5 s" in row.locator("td.fresh").inner_text()
    assert row.evaluate("r => getComputedStyle(r.cells[0]).color") != "rgb(34, 34, 34)"    # visibly greyed


def test_an_alarm_appears_with_its_severity_and_the_acknowledgement_is_recorded(rig, page):
    s = story("alarm")
    s.rake_command(501)
    s.arm_fault(501)
    rig.send(s.close())
    row = page.locator('#alarms tr[data-kind="arm fault"][data-acked="no"]', has_text="rake 501")
    row.wait_for(timeout=WAIT_MS)
    assert row.locator("td").first.inner_text() == "critical"
    assert "to acknowledge" in page.locator("#unacked").inner_text()
    alarm_id = int(row.get_attribute("data-id"))
    page.fill("#operator", "ana")
    row.locator("button.ack").click()
    done = page.locator(f'#alarms tr[data-id="{alarm_id}"][data-acked="yes"]')
    done.wait_for(timeout=WAIT_MS)
    assert "acknowledged by ana" in done.inner_text()
    wait_until(lambda: (alarm_id, "arm fault", "ana") in rig.acks(), 10, what="the ack in the ground ledger")


def test_a_link_outage_is_alarmed_and_the_snapshot_shows_what_changed(rig, page):
    s = story("gap")
    s.map(slides=2)
    s.explore_status(slides=2)
    rig.send(s.close())
    # the page has the map before the outage: the station is shared by this module's tests, and the
    # silence after the previous test is an outage the page may still show (a CPU-hog run did)
    page.wait_for_selector('#latest tr[data-key="rover/explorer/map"]:has-text("slides 2/20")', timeout=WAIT_MS)
    page.wait_for_selector("#link.down", timeout=WAIT_MS)                 # no summary for 2 windows + 1 s
    page.locator('#alarms tr[data-kind="link outage"]').first.wait_for(timeout=WAIT_MS)
    assert "LINK OUT" in page.locator("#gap").inner_text()
    s.map(slides=5)
    s.explore_status(slides=5)
    rig.send(s.close())
    page.wait_for_selector("#gaptable tr:has-text('rover/explorer/map')", timeout=WAIT_MS)
    text = page.locator("#gaptable").inner_text()
    assert "slides 2/20" in text and "slides 5/20" in text


def test_command_history_has_every_command_with_its_outcome_in_both_times(rig, page):
    s = story("commands")
    s.explore(71)
    s.rake_command(601)
    rig.send(s.close())
    s.jamming_stop(601)
    s.explore_status(71, "done", 4)
    rig.send(s.close())
    rake = page.locator("#commands tr[data-kind=rake]", has_text="rake 601")
    rake.wait_for(timeout=WAIT_MS)
    page.wait_for_selector("#commands tr[data-kind=rake]:has-text('stopped_by_detector')", timeout=WAIT_MS)
    cells = rake.locator("td")
    assert cells.nth(1).inner_text().startswith("t=") and cells.nth(2).inner_text().endswith("UTC")
    assert " / " in cells.nth(4).inner_text()                            # the outcome's rover / ground time
    page.locator("#commands tr[data-kind=stop]", has_text="stop rake 601").wait_for(timeout=WAIT_MS)
    page.wait_for_selector("#commands tr[data-kind=explore]:has-text('done: slide 4/20')", timeout=WAIT_MS)


def _ink(page, canvas_id: str) -> int:
    """Pixels of a canvas that are neither blank nor white."""
    return page.evaluate("""id => { const c = document.getElementById(id);
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;
        for (let i = 0; i < d.length; i += 4) if (d[i + 3] > 0 && (d[i] < 245 || d[i + 1] < 245 || d[i + 2] < 245)) n++;
        return n; }""", canvas_id)


def test_the_map_and_the_detection_plot_are_drawn(rig, page):
    s = story("pictures")
    s.rake_command(701, start=(0.05, 0.2), goal=(0.4, 0.2))
    for k in range(4):
        s.detector(701, z=0.4 * k)
        s.force(rake_id=701, n=30, spike=2.0 if k == 3 else 0.0)
        s.advance()
    s.jamming_stop(701, xy=(0.3, 0.2))
    s.map(slides=3)
    rig.send(s.close())
    page.wait_for_selector("#map[data-drawn=yes]", timeout=WAIT_MS)
    page.wait_for_selector("#detection[data-drawn=yes]", timeout=WAIT_MS)
    assert _ink(page, "map") > 20_000                 # the grid covers most of the canvas
    assert _ink(page, "detection") > 500
    assert "1 outline(s)" in page.locator("#mapinfo").inner_text()
    assert "threshold 4.5" in page.locator("#detinfo").inner_text()


def test_the_time_control_pauses_scrolls_back_and_follows_again(rig, page):
    s = story("timecontrol", t0_s=5000.0)
    s.heartbeats()
    rig.send(s.close())
    page.locator('#latest tr[data-key="rover/health/explorer"]', has_text="t=5000.00 s").wait_for(timeout=WAIT_MS)
    page.click("#pause")
    page.select_option("#axis", "rover")
    before = page.evaluate("S.meta.received")
    s.heartbeats()
    s.arm_fault(801)
    rig.send(s.close())
    # paused: the new summary reaches the page but the view stays where it was
    page.wait_for_function("n => S.meta.received > n", arg=before, timeout=WAIT_MS)
    assert page.locator("#alarms tr", has_text="rake 801").count() == 0
    page.locator("#scrub").fill("0")                    # back to the oldest datum held
    assert "showing up to rover" in page.locator("#cursor").inner_text()
    page.click("#live")
    page.locator("#alarms tr", has_text="rake 801").wait_for(timeout=WAIT_MS)
    page.locator('#latest tr[data-key="rover/health/explorer"]', has_text="t=5000.20 s").wait_for(timeout=WAIT_MS)
