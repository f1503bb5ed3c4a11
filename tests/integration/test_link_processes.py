"""The downlink as real processes on private loopback ports (services/tools/harness/link_rig.py LinkRig):
summaries arrive no earlier than the configured light delay; a SIGKILLed and restarted link loses
and duplicates nothing; malformed summaries on the ground are rejected and counted."""
import signal
import time

import pytest

from shared.messages import DownlinkSummary
from services.tools.harness.link_rig import LinkRig
from tests.helpers import free_port_pair, wait_until

pytestmark = pytest.mark.integration


def test_summary_arrives_after_the_configured_delay(tmp_path):
    delay = 1.0
    with LinkRig(tmp_path, free_port_pair(), delay_s=delay) as rig:
        arrivals = {}
        rig.ground_bus.subscribe("ground_summary",
                                 lambda s, _k: arrivals.setdefault(s.header.seq, time.monotonic()))
        pub = rig.rover_bus.publisher("downlink")
        sent = {}
        for i in range(1, 4):
            msg = pub.put(DownlinkSummary(summary_seq=i, window_start_ns=0, window_end_ns=i, items=[]))
            sent[msg.header.seq] = time.monotonic()
        wait_until(lambda: len(arrivals) == 3, 20, what="3 summaries on the ground")
        lat = {k: arrivals[k] - sent[k] for k in sent}
        assert all(v >= delay for v in lat.values()), lat
        wait_until(lambda: rig.ledger_seqs() == [1, 2, 3], 10, what="ground ledger 1..3")


def test_killing_the_link_mid_stream_loses_and_duplicates_nothing(tmp_path):
    with LinkRig(tmp_path, free_port_pair(), delay_s=0.3, loss=0.1, seed=2) as rig:
        published = []
        rig.rover_bus.subscribe("downlink", lambda s, _k: published.append(s.header.seq))
        rig.start_summariser("--window-s", "0.25", "--reoffer-s", "0.5", "--budget-bytes", "1024")
        wait_until(lambda: len(rig.ledger()) >= 5, 30, what="5 summaries delivered before the kill")
        rig.link.send_signal(signal.SIGKILL)
        rig.link.wait(5)
        at_kill = max(published)
        wait_until(lambda: published and max(published) >= at_kill + 4, 20,
                   what="summaries produced while the link is down")
        rig.start_link()
        target = max(published) + 4

        def delivered_through_target():
            seqs = [s.header.seq for s in rig.ledger()]    # the summariser's numbering
            return seqs if seqs and seqs[-1] >= target else None
        seqs = wait_until(delivered_through_target, 40, interval_s=0.1,
                          what=f"summariser summaries up to {target} on the ground")
        assert seqs == list(range(1, len(seqs) + 1)), seqs          # none lost, none twice, in order
        link_seqs = rig.ledger_seqs()
        assert link_seqs == list(range(1, len(link_seqs) + 1))


def test_malformed_summaries_are_rejected_and_counted(tmp_path):
    with LinkRig(tmp_path, free_port_pair(), delay_s=0.1) as rig:
        counters = {}
        rig.ground_bus.subscribe("ground_heartbeat", lambda hb, _k: counters.update(hb.counters),
                                 service="ground_station")
        forged = rig.ground_bus.publisher("ground_summary")
        forged.put_raw(b"\x00 not a summary")
        forged.put_raw(b'{"header": {}, "summary_seq": "one"}')
        forged.put(DownlinkSummary(summary_seq=5, window_start_ns=0, window_end_ns=1, items=[]))  # no link epoch
        wait_until(lambda: counters.get("rejected_summaries", 0) >= 3, 15, interval_s=0.1,
                   what="3 rejections in the ground station heartbeat")
        assert rig.ledger() == []
        assert rig.ground.poll() is None                              # still running
