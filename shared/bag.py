"""Reading GRAINS MCAP recordings ("bags"): info, decoded iteration, CSV export, replay timing, salvage.

Pure helpers (no zenoh) used by `grains bag`, `grains detect --bag`, tests and notebooks. Files
are those of services/logger: one channel per Zenoh key, JSON messages, JSON-Schema schemas.

  info(path)                      keys, counts, rates, duration, schemas (needs a finished file)
  iter_raw(path, topics)          (key, log_time_ns, publish_time_ns, payload bytes), log-time order
  iter_messages(path, topics)     (key, log_time_ns, Message) decoded with the registry's models
  wrench_trace(path, rake_id)     numpy arrays t_s, fx, fy, f_xy, seq (+ sample_ns, log_time_ns)
  export_csv(path, key, out)      flattened rows; wrench rows also get t_s, fx_N, fy_N
  replay(path, sink, rate, ...)   calls sink(key, payload) with the recorded timing, scaled
  recover(path, out)              salvage every complete chunk of a file whose writer died

`topics` filters accept registry names ("wrench", "heartbeat") or key expressions
(`Topic.pattern`, or any zenoh wildcard expression). A file whose writer died has no summary: info/iter raise BagError and say
to run `grains bag recover`.
"""
from __future__ import annotations

import csv
import json
import math
import re
import struct
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared import topics as T
from shared.messages import Message


class BagError(Exception):
    """A file that cannot be read as asked (not MCAP, unfinished, unknown key)."""


# --- selection ----------------------------------------------------------------------------------------
def key_filter(topics: Iterable[str] | None) -> Callable[[str], bool]:
    """A predicate on keys from registry names and/or key expressions (None = everything)."""
    if topics is None:      # every registry key (not the logger's /foxglove/* views of them)
        return lambda key: T.topic_for_key(key) is not None
    patterns = [T.TOPICS[t].pattern if t in T.TOPICS else t for t in topics]
    return lambda key: any(T.key_matches(p, key) for p in patterns)


# --- info ------------------------------------------------------------------------------------------------
@dataclass
class ChannelInfo:
    key: str
    topic_name: str
    schema_name: str
    message_encoding: str
    count: int
    first_ns: int | None = None
    last_ns: int | None = None

    @property
    def rate_hz(self) -> float | None:
        if self.count < 2 or self.first_ns is None or self.last_ns == self.first_ns:
            return None
        return (self.count - 1) / ((self.last_ns - self.first_ns) / 1e9)


@dataclass
class SchemaInfo:
    id: int
    name: str
    encoding: str
    size: int


@dataclass
class BagInfo:
    path: str
    size_bytes: int
    library: str
    messages: int
    start_ns: int
    end_ns: int
    chunks: int
    compression: list[str]
    channels: list[ChannelInfo] = field(default_factory=list)
    schemas: list[SchemaInfo] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9 if self.messages else 0.0

    def as_dict(self) -> dict:
        return {
            "path": self.path, "size_bytes": self.size_bytes, "library": self.library,
            "messages": self.messages, "start_ns": self.start_ns, "end_ns": self.end_ns,
            "duration_s": self.duration_s, "chunks": self.chunks, "compression": self.compression,
            "channels": [{**c.__dict__, "rate_hz": c.rate_hz} for c in self.channels],
            "schemas": [s.__dict__ for s in self.schemas],
        }


def _open_reader(f, path):
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        reader = make_reader(f)
        summary = reader.get_summary()
    except (McapError, ValueError, EOFError, struct.error) as exc:
        raise BagError(f"{path}: not a readable MCAP file ({exc}); if its writer died, "
                       f"try `grains bag recover {path}`") from None
    if summary is None:
        raise BagError(f"{path}: no summary (the writer did not finish it); run `grains bag recover {path}`")
    return reader, summary


def info(path: str | Path) -> BagInfo:
    """Summary of a finished file, from its summary section and chunk indexes (messages not read,
    except to time each channel's first and last message)."""
    path = Path(path)
    with open(path, "rb") as f:
        reader, summary = _open_reader(f, path)
        header = reader.get_header()
        stats = summary.statistics
        counts = dict(stats.channel_message_counts) if stats else {}
        channels = {}
        for cid, ch in sorted(summary.channels.items()):
            schema = summary.schemas.get(ch.schema_id)
            channels[cid] = ChannelInfo(
                key=ch.topic, topic_name=ch.metadata.get("topic_name", ""),
                schema_name=schema.name if schema else "", message_encoding=ch.message_encoding,
                count=counts.get(cid, 0))
        # first/last log time per channel: one pass over the messages in file order (chunks are
        # small; no decoding)
        for _schema, ch, msg in reader.iter_messages(log_time_order=False):
            c = channels[ch.id]
            c.first_ns = msg.log_time if c.first_ns is None else min(c.first_ns, msg.log_time)
            c.last_ns = msg.log_time if c.last_ns is None else max(c.last_ns, msg.log_time)
        return BagInfo(
            path=str(path), size_bytes=path.stat().st_size, library=header.library,
            messages=stats.message_count if stats else sum(counts.values()),
            start_ns=stats.message_start_time if stats else 0, end_ns=stats.message_end_time if stats else 0,
            chunks=len(summary.chunk_indexes),
            compression=sorted({ci.compression or "none" for ci in summary.chunk_indexes}),
            channels=list(channels.values()),
            schemas=[SchemaInfo(s.id, s.name, s.encoding, len(s.data)) for s in summary.schemas.values()])


def format_info(bi: BagInfo) -> str:
    lines = [
        f"file:        {bi.path}",
        f"size:        {bi.size_bytes / 1e6:.3f} MB ({bi.library})",
        f"messages:    {bi.messages} in {bi.chunks} chunk(s), compression {', '.join(bi.compression) or '-'}",
        f"duration:    {bi.duration_s:.3f} s",
    ]
    if bi.messages:
        start = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(bi.start_ns // 1_000_000_000))
        lines.append(f"start:       {start}.{bi.start_ns % 1_000_000_000 // 1_000_000:03d} (log time)")
    lines.append("channels:")
    width = max((len(c.key) for c in bi.channels), default=10)
    for c in bi.channels:
        rate = f"{c.rate_hz:9.2f} Hz" if c.rate_hz is not None else "        - Hz"
        lines.append(f"  {c.key:<{width}}  {c.count:8d} msgs  {rate}  {c.schema_name} [{c.message_encoding}]")
    lines.append("schemas:")
    for s in bi.schemas:
        lines.append(f"  {s.id:3d} {s.name:<32s} {s.encoding:<11s} {s.size} B")
    return "\n".join(lines)


# --- reading -----------------------------------------------------------------------------------------------
def iter_raw(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, int, bytes]]:
    """(key, log_time_ns, publish_time_ns, payload) in log-time order."""
    wanted = key_filter(topics)
    with open(path, "rb") as f:
        reader, summary = _open_reader(f, path)
        keys = [ch.topic for ch in summary.channels.values() if wanted(ch.topic)]
        if not keys:
            return
        for _schema, ch, msg in reader.iter_messages(topics=keys, log_time_order=True):
            yield ch.topic, msg.log_time, msg.publish_time, msg.data


def decode(key: str, payload: bytes) -> Message:
    topic = T.topic_for_key(key)
    if topic is None:
        raise BagError(f"key {key!r} is not in the topic registry")
    return topic.type.model_validate_json(payload)


def iter_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Message]]:
    """(key, log_time_ns, decoded Message) in log-time order: the order the logger received them."""
    for key, log_ns, _pub_ns, payload in iter_raw(path, topics):
        yield key, log_ns, decode(key, payload)


def wrench_trace(path: str | Path, rake_id: int | None = None) -> dict[str, np.ndarray]:
    """The wrench stream of a recording as arrays, in arrival order (what the live detector saw).

    t_s is sample_ns relative to the first selected sample, in seconds. With `rake_id`, only the
    samples tagged with that rake.
    """
    rows = []
    for _key, log_ns, msg in iter_messages(path, ["wrench"]):
        if rake_id is not None and msg.rake_id != rake_id:
            continue
        rows.append((msg.sample_ns, msg.fx, msg.fy, msg.f_xy, msg.header.seq, log_ns,
                     -1 if msg.rake_id is None else msg.rake_id))
    if not rows:
        empty_f, empty_i = np.zeros(0), np.zeros(0, dtype=np.int64)
        return {"t_s": empty_f, "fx": empty_f, "fy": empty_f, "f_xy": empty_f, "seq": empty_i,
                "sample_ns": empty_i, "log_time_ns": empty_i, "rake_id": empty_i}
    sample_ns = np.array([r[0] for r in rows], dtype=np.int64)
    return {
        "t_s": (sample_ns - sample_ns[0]) / 1e9,
        "fx": np.array([r[1] for r in rows], dtype=float),
        "fy": np.array([r[2] for r in rows], dtype=float),
        "f_xy": np.array([r[3] for r in rows], dtype=float),
        "seq": np.array([r[4] for r in rows], dtype=np.int64),
        "sample_ns": sample_ns,
        "log_time_ns": np.array([r[5] for r in rows], dtype=np.int64),
        "rake_id": np.array([r[6] for r in rows], dtype=np.int64),   # -1: not in a rake
    }


# --- export --------------------------------------------------------------------------------------------------
def flatten(obj: dict) -> dict:
    """One CSV row from a message dict: header fields as header_*, nested objects/lists as JSON."""
    row = {}
    for k, v in obj.items():
        if k == "header" and isinstance(v, dict):
            row.update({f"header_{hk}": hv for hk, hv in v.items()})
        elif isinstance(v, (list, dict)):
            row[k] = json.dumps(v, separators=(",", ":"))
        else:
            row[k] = v
    return row


def export_csv(path: str | Path, key: str, out: str | Path) -> int:
    """Write the messages of one key (or registry name / key expression) as CSV; returns the count.

    Columns: log_time_ns, then the flattened message. WrenchSample rows start with t_s, fx_N, fy_N
    (t_s = sample_ns relative to the first exported sample), the detector's CSV format.
    """
    writer = None
    first_sample_ns = None
    n = 0
    with open(out, "w", newline="", encoding="utf-8") as f:
        for k, log_ns, _pub_ns, payload in iter_raw(path, [key]):
            obj = json.loads(payload)
            row = {"log_time_ns": log_ns, **flatten(obj)}
            if T.topic_for_key(k) is not None and T.topic_for_key(k).type.__name__ == "WrenchSample":
                first_sample_ns = obj["sample_ns"] if first_sample_ns is None else first_sample_ns
                row = {"t_s": (obj["sample_ns"] - first_sample_ns) / 1e9, "fx_N": obj["fx"], "fy_N": obj["fy"], **row}
            if writer is None:
                writer = csv.DictWriter(f, fieldnames=list(row), extrasaction="ignore")
                writer.writeheader()
            writer.writerow(row)
            n += 1
    if n == 0:
        Path(out).unlink()
        raise BagError(f"{path}: no messages on {key!r}")
    return n


# --- replay ----------------------------------------------------------------------------------------------------
def replay(path: str | Path, sink: Callable[[str, bytes], None], *, rate: float = 1.0,
           topics: Iterable[str] | None = None, stop: Callable[[], bool] | None = None,
           sleep: Callable[[float], None] = time.sleep, now: Callable[[], float] = time.monotonic) -> int:
    """Call sink(key, payload) for every message in log-time order, spaced by the recorded log
    times divided by `rate` (math.inf: as fast as possible). Returns how many were sent."""
    t0_log = None
    t0_wall = 0.0
    sent = 0
    for key, log_ns, _pub_ns, payload in iter_raw(path, topics):
        if stop is not None and stop():
            break
        if t0_log is None:
            t0_log, t0_wall = log_ns, now()
        elif math.isfinite(rate):
            due = t0_wall + (log_ns - t0_log) / 1e9 / rate
            delay = due - now()
            if delay > 0:
                sleep(delay)     # pacing to the recorded timing
        sink(key, payload)
        sent += 1
    return sent


def key_parts(topic: T.Topic, key: str) -> dict[str, str]:
    """The placeholder values of a concrete key, e.g. {'service': 'logger'} for a heartbeat key."""
    regex = "^" + re.sub(r"\\{(\w+)\\}", r"(?P<\1>[^/]+)", re.escape(topic.key_template)) + "$"
    m = re.match(regex, key)
    if m is None:
        raise BagError(f"key {key!r} does not match topic {topic.name} ({topic.key_template})")
    return m.groupdict()


# --- salvage ---------------------------------------------------------------------------------------------------
@dataclass
class RecoverReport:
    source: str
    out: str
    messages: int
    channels: int
    schemas: int
    stopped_by: str          # "end of file" or the error that ended the salvage


def recover(path: str | Path, out: str | Path) -> RecoverReport:
    """Copy every schema, channel and message of every complete (CRC-checked) chunk of `path`
    into a new, finished file `out`, stopping at the first truncated or corrupt record."""
    from mcap.records import Channel, Header, Message as McapMessage, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    path, out = Path(path), Path(out)
    if path.resolve() == out.resolve():
        raise BagError("recover writes a new file: --out must differ from the input")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    messages = 0
    stopped_by = "end of file"
    with open(path, "rb") as f, open(out, "wb") as fo:
        writer = Writer(fo, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
        started = False
        try:
            for rec in StreamReader(f, validate_crcs=True, record_size_limit=1 << 30).records:
                if isinstance(rec, Header):
                    writer.start(profile=rec.profile, library=rec.library)
                    started = True
                    continue
                if not started:
                    writer.start()
                    started = True
                if isinstance(rec, Schema) and rec.id not in schema_ids:
                    schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel) and rec.id not in channel_ids:
                    channel_ids[rec.id] = writer.register_channel(
                        rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0), dict(rec.metadata))
                elif isinstance(rec, McapMessage) and rec.channel_id in channel_ids:
                    writer.add_message(channel_ids[rec.channel_id], log_time=rec.log_time, data=rec.data,
                                       publish_time=rec.publish_time, sequence=rec.sequence)
                    messages += 1
        except Exception as exc:   # a salvage stops at whatever is broken, whatever the error type
            stopped_by = f"{type(exc).__name__}: {exc}"[:200] or type(exc).__name__
        if not started:
            writer.start()
        writer.finish()
    return RecoverReport(str(path), str(out), messages, len(channel_ids), len(schema_ids), stopped_by)
