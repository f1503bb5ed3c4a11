"""Re-record the detector replay fixture in one command:

    .venv/bin/python tests/replay/make_fixture.py            # writes tests/replay/fixtures/sand_cylinder_stop.mcap

Runs the real graph on a private loopback port under `grains up` with a temporary registry (no auth):
sim (scene four_cylinders_sand, sim clock as fast as the consumers allow), ft_reader, arm_driver,
jamming_detector (deploy/calibration/sand.json) and the logger; sends one spiral rake at the
calibrated MV* along y = 0.205 m toward cylinder_2 (x = 0.32 m), which the live detector must stop;
stops the graph (SIGINT, by PID) and trims the recording to what the replay needs: the rake's wrench
samples, the detector's records (detector_rake, detector_refit), its stop and alarm, the rake
command and result and the calibration. Run it again whenever the detector core changes (the
recorded decisions are the core's): the test then checks the new core replays its own live run.
"""
from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from services.logger.core import McapRecorder          # noqa: E402
from shared import bag                                 # noqa: E402
from shared import topics as T                         # noqa: E402
from tests.helpers import env, free_port, free_port_pair, grains_cmd, registry_toml   # noqa: E402

FIXTURE = REPO / "tests" / "replay" / "fixtures" / "sand_cylinder_stop.mcap"
KEPT_TOPICS = ("wrench", "detector_rake", "detector_refit", "stop", "alarm", "rake_cmd", "rake_result", "calibration")
START, GOAL, MV, CR, AV, DEPTH = (0.04, 0.205), (0.45, 0.205), 0.7, 0.02, 0.01, 0.04
# Not as fast as possible: the cold first fit (period scan, ~1.5 s wall) would land ~900 samples
# late, when the rod already touches the cylinder (the sim only waits for the detector in the
# last --hold-margin samples of a horizon); at 2x real time it lands ~200 samples late.
SPEED = 2.0

def processes(can: str, cal_dir: Path, bag_dir: Path, speed: float) -> list[dict]:
    return [
        {"name": "sim", "args": ["--scene", "four_cylinders_sand", "--seed", "0", "--speed", str(speed), "--can-channel", can,
                                 "--flow-consumers", "ft_reader,jamming_detector,logger", "--penetrate-speed", "0.05"]},
        {"name": "ft_reader", "args": ["--can-interface", "grains_loopback", "--can-channel", can, "--flow-ack"]},
        {"name": "arm_driver", "args": ["--backend", "sim", "--require-detector", "true", "--penetrate-speed", "0.05",
                                        "--workspace", "0.02,0.60,0.02,0.62"]},
        {"name": "jamming_detector", "args": ["--material", "sand", "--calibration-dir", str(cal_dir)]},
        {"name": "logger", "args": ["--out", str(bag_dir)]},
    ]


def _wait_ready(ep: str, deadline_s: float) -> None:
    from shared.bus import ZenohBus
    from shared.zenoh_config import client_config

    beats: dict = {}
    with ZenohBus("make_fixture", client_config(ep), retry_s=30.0) as bus:
        bus.subscribe("heartbeat", lambda m, _k: beats.__setitem__(m.service, m))
        deadline = time.monotonic() + deadline_s
        needed = ("ft_reader", "arm_driver", "jamming_detector", "logger", "sim")
        while not all(beats.get(n) and beats[n].ready for n in needed):
            if time.monotonic() > deadline:
                raise SystemExit(f"graph not ready: {sorted((n, b.ready) for n, b in beats.items())}")
            time.sleep(0.2)      # polling a deadline-bounded wait


def trim(src: Path, out: Path) -> dict:
    """Copy the replay's keys of one rake into a small finished MCAP file; returns counts."""
    rakes = [m for _k, _t, m in bag.iter_messages(src, ["detector_rake"])]
    ended = [m for m in rakes if m.state == "ended"]
    if len(ended) != 1:
        raise SystemExit(f"{src}: expected one detector rake, got {len(ended)} ended records")
    first, last = ended[0].first_seq, ended[0].last_seq
    tmp = Path(tempfile.mkdtemp(prefix="grains_trim_"))
    rec = McapRecorder(tmp, [T.topic(n) for n in KEPT_TOPICS], chunk_bytes=4 << 20, flush_s=1e9,
                       run_stamp="fixture")
    counts: dict[str, int] = {}
    for key, log_ns, _pub, payload in bag.iter_raw(src, KEPT_TOPICS):
        name = T.topic_for_key(key).name
        if name == "wrench":
            seq = json.loads(payload)["sensor_seq"]
            if not first <= seq <= last:
                continue
        rec.write(key, payload, log_ns)
        counts[name] = counts.get(name, 0) + 1
    rec.finish()
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(rec.paths[0]), out)
    shutil.rmtree(tmp, ignore_errors=True)
    return counts


def record(out: Path, keep: bool, speed: float) -> None:
    work = Path(tempfile.mkdtemp(prefix="grains_fixture_"))
    port, can = free_port_pair(), f"tcp/127.0.0.1:{free_port()}"
    ep = f"tcp/127.0.0.1:{port}"
    reg = work / "processes.toml"
    reg.write_text(registry_toml(port, clock="sim", defaults={"restart": "never", "startup_grace_s": 30.0, "watchdog_s": 20.0},
                                 processes=processes(can, REPO / "deploy" / "calibration", work / "bag", speed)))
    up = subprocess.Popen(grains_cmd("up", "--profile", "sim", "--registry", str(reg), "--port", str(port),
                                     "--quiet", "--log-dir", str(work / "logs")),
                          cwd=REPO, env=env(), stdin=subprocess.DEVNULL)
    try:
        _wait_ready(ep, 90.0)
        rake = subprocess.run(grains_cmd("rake", "--connect", ep, "--start", f"{START[0]},{START[1]}",
                                         "--goal", f"{GOAL[0]},{GOAL[1]}", "--mv", str(MV), "--cr", str(CR),
                                         "--av", str(AV), "--depth", str(DEPTH), "--timeout", "600"),
                              cwd=REPO, env=env(), capture_output=True, text=True, timeout=700)
        print(rake.stdout.strip() or rake.stderr.strip())
        result = json.loads(rake.stdout) if rake.stdout.strip() else {}
        if result.get("outcome") != "stopped_by_detector":
            raise SystemExit(f"the live detector did not stop the rake: {result or rake.stderr}")
    finally:
        up.send_signal(signal.SIGINT)
        try:
            up.wait(60)
        except subprocess.TimeoutExpired:
            up.kill()
            up.wait(10)
    files = sorted((work / "bag").glob("*.mcap"))
    if len(files) != 1:
        raise SystemExit(f"expected one recording in {work / 'bag'}, got {files}")
    counts = trim(files[0], out)
    print(f"wrote {out} ({out.stat().st_size / 1e3:.0f} kB): {counts}")
    if keep:
        print(f"full recording and logs kept in {work}")
    else:
        shutil.rmtree(work, ignore_errors=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=FIXTURE)
    p.add_argument("--keep", action="store_true", help="keep the full recording and the process logs")
    p.add_argument("--speed", type=float, default=SPEED, help="sim time / wall time (0: as fast as consumers allow)")
    a = p.parse_args()
    record(a.out, a.keep, a.speed)


if __name__ == "__main__":
    main()
