"""`grains bench link --json`: delivery, order and latency of the store-and-forward link.

1. In process, on a simulated clock (ManualClock stepped by `--dt-s`): the protocol core
   (Outbox + SpaceLink) and the ground's GroundLedger exchange summaries and acks exactly as the
   services do, minus Zenoh. So a 60 s outage with a 1.3 s light delay costs milliseconds of wall
   time. Default: 10 % loss each way, a 60 s outage starting at 30 s, one summary every 2 s.
2. A short real-process run: two routers, space_link and ground_station as processes on private
   loopback ports; this process publishes summaries on the rover router and watches the ground's
   arrivals (0.3 s delay, 10 % loss, 1 s outage by default).
Latencies are from the offer to the rover-side link to the first in-order delivery on the ground.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.messages import DownlinkSummary, Header, LinkAck
from services.ground_station.core import GroundLedger, validate
from services.space_link.core import NS, LinkParams, Outbox, SpaceLink


def make_summary(i: int, t_ns: int, source: str = "bench") -> bytes:
    """A stamped summary as the summariser would publish it (number i, at rover time t_ns)."""
    s = DownlinkSummary(header=Header(schema_name=DownlinkSummary.SCHEMA, schema_version=DownlinkSummary.VERSION,
                                      stamp_ns=t_ns, wall_ns=t_ns, seq=i, source=source),
                        summary_seq=i, window_start_ns=max(0, t_ns - 2 * NS), window_end_ns=t_ns, items=[])
    return s.model_dump_json().encode()


@dataclass
class SimResult:
    offered: int = 0
    delivered_seqs: list[int] = field(default_factory=list)
    latencies_s: list[float] = field(default_factory=list)
    ground_copies: int = 0
    ground_duplicates: int = 0
    stats: dict = field(default_factory=dict)
    sim_s: float = 0.0

    @property
    def in_order(self) -> bool:
        return self.delivered_seqs == list(range(1, len(self.delivered_seqs) + 1))


def simulate(params: LinkParams, n: int = 100, interval_s: float = 2.0, dt_s: float = 0.05,
             max_sim_s: float = 3600.0, outbox_path: str = ":memory:", ledger_path: str = ":memory:",
             restart_link_at_s: float | None = None, restart_ground_at_s: float | None = None) -> SimResult:
    """Run the link protocol core in-process on a simulated clock until all `n` are delivered."""
    res = SimResult()
    now = 0
    outbox = Outbox(outbox_path)
    link = SpaceLink(outbox, params, start_ns=0)
    ledger = GroundLedger(ledger_path)
    offered_at: dict[int, int] = {}
    dt = int(dt_s * NS)
    restarted_link = restarted_ground = False
    while len(res.delivered_seqs) < n and now <= max_sim_s * NS:
        if restart_link_at_s is not None and not restarted_link and now >= restart_link_at_s * NS:
            # a link process restart: the outbox reopens from disk, frames in flight are gone
            restarted_link = True
            outbox.close()
            outbox = Outbox(outbox_path)
            link = SpaceLink(outbox, params, start_ns=0)
        if restart_ground_at_s is not None and not restarted_ground and now >= restart_ground_at_s * NS:
            restarted_ground = True
            ledger.close()
            ledger = GroundLedger(ledger_path)
        while res.offered < n and now >= res.offered * int(interval_s * NS):
            res.offered += 1
            seq, _status = link.offer(make_summary(res.offered, now))
            offered_at[seq] = now
        out = link.step(now)
        for payload in out.to_ground:
            summary, why = validate(payload)
            assert summary is not None, why     # the harness only carries its own summaries
            res.ground_copies += 1
            status, delivered = ledger.accept(summary, payload, now)
            if status == "duplicate":
                res.ground_duplicates += 1
            for s in delivered:
                res.delivered_seqs.append(s.summary_seq)
                res.latencies_s.append((now - offered_at.get(s.summary_seq, now)) / NS)
            link.ground_ack(LinkAck(summary_seq=summary.summary_seq, link_epoch=summary.link_epoch)
                            .model_dump_json().encode(), now)
        now += dt
    res.sim_s = now / NS
    res.stats = link.stats()
    outbox.close()
    ledger.close()
    return res


def _figures(res: SimResult, n: int) -> dict:
    lat = np.array(res.latencies_s) if res.latencies_s else np.array([np.nan])
    return {
        "offered": res.offered, "delivered": len(res.delivered_seqs), "delivery_ratio": len(res.delivered_seqs) / n,
        "in_order": res.in_order, "duplicates_delivered": len(res.delivered_seqs) - len(set(res.delivered_seqs)),
        "ground_copies_received": res.ground_copies, "ground_duplicate_copies": res.ground_duplicates,
        "retransmissions": res.stats.get("retransmissions"), "down_lost_random": res.stats.get("down_lost_random"),
        "down_lost_outage": res.stats.get("down_lost_outage"), "up_lost": res.stats.get("up_lost_random", 0)
        + res.stats.get("up_lost_outage", 0),
        "latency_s_p50": round(float(np.percentile(lat, 50)), 3), "latency_s_p99": round(float(np.percentile(lat, 99)), 3),
        "latency_s_max": round(float(lat.max()), 3), "sim_s": round(res.sim_s, 2),
    }


def bench_link_arguments(parser) -> None:
    parser.add_argument("--n", type=int, default=200, help="summaries in the simulated run")
    parser.add_argument("--delay-s", type=float, default=1.3)
    parser.add_argument("--loss", type=float, default=0.10)
    parser.add_argument("--outage-at", type=float, default=30.0)
    parser.add_argument("--outage-s", type=float, default=60.0)
    parser.add_argument("--bandwidth-bps", type=float, default=1024.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--real-n", type=int, default=30, help="summaries in the real-process run (0 = skip)")
    parser.add_argument("--real-port", type=int, default=17960, help="rover router port (ground: +1)")


def bench_link(args) -> dict:
    params = LinkParams(delay_s=args.delay_s, bandwidth_bps=args.bandwidth_bps or None, loss=args.loss,
                        outages=((args.outage_at, args.outage_s),), seed=args.seed)
    t0 = time.perf_counter()
    # long enough for everything to get through: the offers, the outage and many retransmissions
    horizon_s = args.n * 2.0 + args.outage_s + 20 * params.rto
    res = simulate(params, n=args.n, interval_s=2.0, max_sim_s=horizon_s)
    sim = _figures(res, args.n)
    sim["wall_s"] = round(time.perf_counter() - t0, 2)
    sim["params"] = {"delay_s": args.delay_s, "loss": args.loss, "outage": [args.outage_at, args.outage_s],
                     "bandwidth_bps": args.bandwidth_bps, "rto_s": params.rto, "interval_s": 2.0}
    out = {"simulated": sim}
    if args.real_n:
        out["real_processes"] = real_run(args.real_n, args.real_port, loss=args.loss, seed=args.seed)
    return out


def real_run(n: int, port: int, *, delay_s: float = 0.3, loss: float = 0.1, outage: tuple[float, float] = (2.0, 1.0),
             seed: int = 1, timeout_s: float = 60.0) -> dict:
    """Routers, space_link and ground_station as real processes; this process plays the summariser."""
    import tempfile

    from services.tools.harness.link_rig import LinkRig

    with tempfile.TemporaryDirectory(prefix="grains-bench-link-") as tmp, \
            LinkRig(Path(tmp), port, delay_s=delay_s, loss=loss, outage=outage, seed=seed) as rig:
        sent_at: dict[int, float] = {}
        arrivals: dict[int, float] = {}
        copies = [0]

        def on_ground(summary, _key):
            copies[0] += 1
            arrivals.setdefault(summary.header.seq, time.monotonic())

        rig.ground_bus.subscribe("ground_summary", on_ground)
        pub = rig.rover_bus.publisher("downlink")
        t_start = time.monotonic()
        for i in range(1, n + 1):
            msg = DownlinkSummary(summary_seq=i, window_start_ns=0, window_end_ns=i, items=[])
            pub.put(msg)
            sent_at[msg.header.seq] = time.monotonic()
            time.sleep(0.1)     # pacing the offered load (one summary per 0.1 s), not synchronisation
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and len(rig.ledger_seqs()) < n:
            time.sleep(0.1)     # polling the ground ledger with a deadline
        seqs = rig.ledger_seqs()
        lat = np.array([arrivals[k] - sent_at[k] for k in arrivals if k in sent_at]) if arrivals else np.array([np.nan])
        return {"offered": n, "delivered": len(seqs), "in_order": seqs == list(range(1, len(seqs) + 1)),
                "duplicates_delivered": len(seqs) - len(set(seqs)), "ground_copies_seen": copies[0],
                "first_arrival_latency_s_p50": round(float(np.percentile(lat, 50)), 3),
                "first_arrival_latency_s_max": round(float(lat.max()), 3),
                "wall_s": round(time.monotonic() - t_start, 2),
                "params": {"delay_s": delay_s, "loss": loss, "outage": list(outage)}}
