"""The store-and-forward protocol core on a simulated clock: delay, loss, reorder, outage,
retransmission, restarts of either end; every summary exactly once and in order."""
import numpy as np
import pytest

from shared.clock import ManualClock
from shared.messages import DownlinkSummary, LinkAck
from services.ground_station.core import GroundLedger, validate
from services.tools.bench.link import make_summary, simulate
from services.space_link.core import NS, Channel, LinkParams, Outbox, SpaceLink, parse_delay


def test_delay_presets_and_seconds():
    assert parse_delay("moon") == 1.3
    assert parse_delay("mars-min") == 180.0 and parse_delay("mars-max") == 1320.0
    assert parse_delay("2.5") == 2.5
    with pytest.raises(ValueError):
        parse_delay("venus")


def test_channel_delay_bandwidth_and_outage():
    ch = Channel(LinkParams(delay_s=1.0, bandwidth_bps=100.0, outages=((10.0, 5.0),)), 0, np.random.default_rng(0))
    tx_end = ch.send(b"x" * 50, 0)
    assert tx_end == NS // 2                         # 50 B at 100 B/s
    assert ch.due(int(1.49 * NS)) == [] and ch.due(int(1.5 * NS)) == [b"x" * 50]
    ch.send(b"y", 11 * NS)                           # transmitted inside the outage: lost
    assert ch.stats.lost_outage == 1 and ch.due(100 * NS) == []


def test_delivery_waits_for_the_delay_on_a_manual_clock():
    clock = ManualClock(0)
    link = SpaceLink(Outbox(), LinkParams(delay_s=1.3, bandwidth_bps=None), start_ns=clock.now_ns())
    assert link.offer(make_summary(1, 0)) == (1, "new")
    arrived = []
    while not arrived:
        arrived = link.step(clock.now_ns()).to_ground
        if not arrived:
            clock.tick(0.01)
    assert clock.now_ns() >= int(1.3 * NS)
    s = DownlinkSummary.model_validate_json(arrived[0])
    assert s.summary_seq == 1 and s.link_epoch == link.outbox.epoch


def test_reoffer_is_deduplicated_by_content():
    box = Outbox()
    payload = make_summary(7, 123)
    assert box.intake(payload) == (1, "new")
    assert box.intake(payload) == (1, "duplicate")
    assert box.intake(make_summary(9, 456)) == (None, "gap")     # 8 first: the publisher's order
    assert box.intake(make_summary(8, 400)) == (2, "new")
    assert box.intake(make_summary(1, 999)) == (3, "new")        # seq 1: the publisher restarted


def test_retransmits_until_acked_and_stops_after():
    p = LinkParams(delay_s=1.0, bandwidth_bps=None, rto_s=3.0)
    link = SpaceLink(Outbox(), p, start_ns=0)
    link.offer(make_summary(1, 0))
    copies = []
    for step in range(0, 1000):                 # 10 s in 10 ms steps, ground never acks
        copies += link.step(step * NS // 100).to_ground
    assert len(copies) >= 3 and link.retransmissions >= 2
    s = DownlinkSummary.model_validate_json(copies[0])
    link.ground_ack(LinkAck(summary_seq=s.summary_seq, link_epoch=s.link_epoch).model_dump_json().encode(), 10 * NS)
    acks = []
    for step in range(1000, 1200):
        acks += link.step(step * NS // 100).acks_to_rover
    assert [a.summary_seq for a in acks] == [1] and link.outbox.counts()["pending"] == 0
    before = link.down.stats.frames
    for step in range(1200, 2000):
        link.step(step * NS // 100)
    assert link.down.stats.frames == before      # nothing pending, nothing sent


def test_acks_of_another_epoch_are_ignored():
    link = SpaceLink(Outbox(), LinkParams(delay_s=0.1, bandwidth_bps=None), start_ns=0)
    link.offer(make_summary(1, 0))
    link.step(0)
    link.ground_ack(LinkAck(summary_seq=1, link_epoch="other").model_dump_json().encode(), 0)
    link.step(NS)
    assert link.foreign_acks == 1 and link.outbox.counts()["pending"] == 1


def test_ledger_holds_back_out_of_order_and_drops_duplicates():
    ledger = GroundLedger()
    link_box = Outbox()
    payloads = []
    for i in range(1, 6):
        link_box.intake(make_summary(i, i * NS))
    payloads = [p for _s, p in link_box.pending()]
    order = [2, 4, 1, 1, 5, 3, 2]              # seq numbers as they arrive
    delivered, statuses = [], []
    for seq in order:
        s, why = validate(payloads[seq - 1])
        assert s is not None, why
        status, out = ledger.accept(s, payloads[seq - 1], 0)
        statuses.append(status)
        delivered += [d.summary_seq for d in out]
    assert delivered == [1, 2, 3, 4, 5]
    assert statuses == ["held", "held", "delivered", "duplicate", "held", "delivered", "duplicate"]


@pytest.mark.parametrize("loss,outage", [(0.0, ()), (0.3, ()), (0.1, ((20.0, 60.0),))])
def test_exactly_once_in_order_with_loss_and_outage(loss, outage):
    res = simulate(LinkParams(delay_s=1.3, bandwidth_bps=2048.0, loss=loss, outages=outage, seed=3), n=60,
                   interval_s=1.0, max_sim_s=2000)
    assert res.delivered_seqs == list(range(1, 61))
    if loss:
        assert res.stats["retransmissions"] > 0
    if outage:
        assert max(res.latencies_s) >= 60.0 - 1.0    # held through the outage, then delivered


def test_restart_of_link_and_ground_loses_and_duplicates_nothing(tmp_path):
    res = simulate(LinkParams(delay_s=1.3, bandwidth_bps=None, loss=0.1, seed=5), n=50, interval_s=1.0,
                   outbox_path=str(tmp_path / "outbox.sqlite"), ledger_path=str(tmp_path / "ledger.sqlite"),
                   restart_link_at_s=20.3, restart_ground_at_s=35.7, max_sim_s=2000)
    assert res.delivered_seqs == list(range(1, 51))


def test_outbox_survives_reopen(tmp_path):
    path = str(tmp_path / "q.sqlite")
    box = Outbox(path)
    epoch = box.epoch
    box.intake(make_summary(1, 1))
    box.intake(make_summary(2, 2))
    box.ack(1)
    box.close()
    again = Outbox(path)
    assert again.epoch == epoch and [s for s, _p in again.pending()] == [2]
    assert again.intake(make_summary(3, 3)) == (3, "new")


def test_malformed_summaries_are_rejected():
    assert validate(b"not json")[0] is None
    assert validate(b'{"header": {}, "summary_seq": 1}')[0] is None
    unsequenced = make_summary(1, 0)             # straight from a summariser: no link epoch
    assert validate(unsequenced) == (None, "no link sequence (not from the space link)")


def test_a_link_is_quiet_only_with_nothing_on_the_air_or_unacknowledged():
    """The service polls a quiet link slowly (it waits for its next input): quiet must mean no step
    has anything to do."""
    link = SpaceLink(Outbox(), LinkParams(delay_s=1.0, bandwidth_bps=None, rto_s=5.0), start_ns=0)
    assert link.quiet()
    assert link.offer(make_summary(1, 0))[1] == "new"
    assert not link.quiet()                                 # unacknowledged
    link.step(0)
    assert not link.quiet()                                 # on the air
    arrived = link.step(NS).to_ground
    assert len(arrived) == 1 and not link.quiet()           # still unacknowledged
    s = DownlinkSummary.model_validate_json(arrived[0])
    link.ground_ack(LinkAck(summary_seq=s.summary_seq, link_epoch=s.link_epoch).model_dump_json().encode(), NS)
    assert not link.quiet()                                 # the ack on the air
    assert [a.summary_seq for a in link.step(2 * NS).acks_to_rover] == [1]
    assert link.quiet()
