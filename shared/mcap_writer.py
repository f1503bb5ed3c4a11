"""The MCAP writer: raw (key, payload, log_time) records in, rotated MCAP files out.

Shared by the logger (the flight recorder) and the ground station (its archive); no zenoh here.

File layout (what Foxglove and shared/bag.py expect):
  * one channel per concrete Zenoh key (topic = the key; a heartbeat key per service),
    message encoding "json", channel metadata {"topic_name", "schema_version"};
  * one schema per message type, encoding "jsonschema", the pydantic `model_json_schema()`;
  * log_time = receive wall time (ns), publish_time = header.wall_ns, sequence = header.seq;
  * zstd chunks of at most `chunk_bytes` (uncompressed), and a chunk is also closed and flushed to
    the OS every `flush_s` of log time, so a crash (SIGKILL, OOM) loses at most the records of the
    open chunk: a fraction of a second. The mcap Writer only bounds chunks by size; `Writer.flush()`
    (mcap >= 1.2) closes the open chunk, which gives the time bound.
  * rotation when a file reaches `rotate_bytes` or spans `rotate_s`; files are named
    `grains_<run start YYYYmmdd-HHMMSS>_<NNN>.mcap`, NNN counting from 000 within the run, so the
    files of one recording sort together.
"""
from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

from mcap.writer import CompressionType, Writer

from shared import topics as T

PROFILE = ""                     # no ROS-style profile: plain JSON / JSON Schema
LIBRARY = "grains-logger"
DEFAULT_CHUNK_BYTES = 32 * 1024  # ~0.2 s of the nominal stream (wrench + probe_state + clock)
DEFAULT_FLUSH_S = 0.25

_HEADER_OBJECT = re.compile(rb'^\{"header":(\{[^{}]*\})')
_WALL_NS = re.compile(rb'"wall_ns":(-?\d+)')
_SEQ = re.compile(rb'"seq":(\d+)')
_INT_FIELD = "\"{}\":(-?\\d+)"


def schema_bytes(topic: T.Topic) -> bytes:
    """The JSON Schema of a topic's message type, as stored in the file."""
    schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", **topic.type.model_json_schema()}
    return json.dumps(schema, separators=(",", ":")).encode()


def header_stamps(payload: bytes) -> tuple[int, int] | None:
    """(header.wall_ns, header.seq) of an encoded message, or None if it is not one of ours.

    Fast path: our publishers write the header first (pydantic field order) and compactly; a regex
    over the header object costs ~1 us instead of ~10 us for json.loads of the whole payload.
    """
    m = _HEADER_OBJECT.match(payload)
    if m is not None:
        head = m.group(1)
        wall, seq = _WALL_NS.search(head), _SEQ.search(head)
        if wall is not None and seq is not None:
            return int(wall.group(1)), int(seq.group(1))
    try:
        header = json.loads(payload)["header"]
        return int(header["wall_ns"]), int(header["seq"])
    except (ValueError, TypeError, KeyError):
        return None


def file_name(run_stamp: str, index: int) -> str:
    return f"grains_{run_stamp}_{index:03d}.mcap"


@dataclass
class RecorderStats:
    written: int = 0                         # messages in finished or open files
    rejected: int = 0                        # payloads that were not a GRAINS message
    unknown_key: int = 0                     # keys the registry does not know
    files: int = 0
    bytes_closed: int = 0                    # size of the files already finished
    derived: int = 0                         # view messages (e.g. Foxglove's) written beside them
    per_topic: dict[str, int] = field(default_factory=dict)
    last_seq: dict[str, int] = field(default_factory=dict)   # topic name -> header.seq last written
    progress: dict[str, int] = field(default_factory=dict)   # topic name -> progress field last written


class McapRecorder:
    """Writes records to rotated MCAP files in `out_dir`. Not thread-safe: one writer thread."""

    def __init__(self, out_dir: str | Path, topics: list[T.Topic] | None = None, *,
                 chunk_bytes: int = DEFAULT_CHUNK_BYTES, flush_s: float = DEFAULT_FLUSH_S,
                 rotate_bytes: int | None = None, rotate_s: float | None = None,
                 run_stamp: str | None = None, progress_fields: dict[str, str] | None = None,
                 views=None):
        """`progress_fields` {topic name: integer field}: remember that field of the last message
        written (e.g. the wrench `sensor_seq`, which the simulator's flow gate counts in).
        `views`: extra channels derived from some topics (the logger's Foxglove views): an object with
        `sources` (topic names), `derive(topic_name, payload) -> [(channel, schema name, data)]` and
        `schema_bytes(schema name)`."""
        self._views = views
        self.out_dir = Path(out_dir)
        self.topics = list(topics) if topics is not None else T.logged_topics()
        self.chunk_bytes = chunk_bytes
        self.flush_ns = int(flush_s * 1e9)
        self.rotate_bytes = rotate_bytes or None
        self.rotate_ns = int(rotate_s * 1e9) if rotate_s else None
        self.run_stamp = run_stamp or time.strftime("%Y%m%d-%H%M%S", time.localtime())
        self.stats = RecorderStats()
        self.paths: list[Path] = []
        self._schema_cache = {t.name: schema_bytes(t) for t in self.topics}
        self._topic_of_key: dict[str, T.Topic | None] = {}
        self._file = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}      # key -> channel id in the open file
        self._schemas: dict[str, int] = {}       # topic name -> schema id in the open file
        self._progress = {name: re.compile(_INT_FIELD.format(f).encode())
                          for name, f in (progress_fields or {}).items()}
        self._file_start_ns = 0
        self._unflushed = 0
        self._last_flush_ns = 0

    # --- writing ----------------------------------------------------------------------------------
    def write(self, key: str, payload: bytes, log_time_ns: int) -> bool:
        """Record one payload received on `key` at wall time `log_time_ns`. False if not recorded."""
        topic = self._topic(key)
        if topic is None:
            self.stats.unknown_key += 1
            return False
        stamps = header_stamps(payload)
        if stamps is None:
            self.stats.rejected += 1
            return False
        wall_ns, seq = stamps
        if self._writer is None:
            self._open(log_time_ns)
        elif self._should_rotate(log_time_ns):
            self._close()
            self._open(log_time_ns)
        channel = self._channels.get(key)
        if channel is None:
            channel = self._register(key, topic)
        self._writer.add_message(channel, log_time=log_time_ns, data=payload, publish_time=wall_ns,
                                 sequence=seq & 0xFFFFFFFF)
        self._unflushed += 1
        st = self.stats
        if self._views is not None and topic.name in self._views.sources:
            for view_topic, schema_name, data in self._views.derive(topic.name, payload):
                self._writer.add_message(self._register_view(view_topic, schema_name), log_time=log_time_ns,
                                         data=data, publish_time=wall_ns, sequence=seq & 0xFFFFFFFF)
                st.derived += 1
        st.written += 1
        st.per_topic[topic.name] = st.per_topic.get(topic.name, 0) + 1
        st.last_seq[topic.name] = seq
        progress = self._progress.get(topic.name)
        if progress is not None:
            m = progress.search(payload)
            if m is not None:
                st.progress[topic.name] = int(m.group(1))
        return True

    def _register_view(self, view_topic: str, schema_name: str) -> int:
        channel = self._channels.get(view_topic)
        if channel is None:
            schema = self._schemas.get(schema_name)
            if schema is None:
                schema = self._writer.register_schema(name=schema_name, encoding="jsonschema",
                                                      data=self._views.schema_bytes(schema_name))
                self._schemas[schema_name] = schema
            channel = self._channels[view_topic] = self._writer.register_channel(
                topic=view_topic, message_encoding="json", schema_id=schema, metadata={"view_of": "grains"})
        return channel

    def tick(self, now_ns: int) -> bool:
        """Close the open chunk if it has waited `flush_s`; call often from the writer loop."""
        if self._writer is not None and self._unflushed and now_ns - self._last_flush_ns >= self.flush_ns:
            self.flush(now_ns)
            return True
        return False

    def flush(self, now_ns: int | None = None) -> None:
        if self._writer is None:
            return
        self._writer.flush()     # ends the chunk and flushes the stream to the OS
        self._unflushed = 0
        self._last_flush_ns = time.time_ns() if now_ns is None else now_ns

    def finish(self) -> None:
        """Finish the open file (summary, indexes, footer). Idempotent."""
        if self._writer is not None:
            self._close()

    def abandon(self) -> None:
        """Give up the open file without finishing it (a write failed: disk full). What reached the
        disk stays readable up to its last complete chunk (`grains bag recover`); the next write
        opens a new file."""
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                pass
        self._writer, self._file = None, None
        self._unflushed = 0

    def note_progress(self, key: str, payload: bytes) -> None:
        """Advance the progress fields for a record that is dropped, not written (so flow acks go on)."""
        topic = self._topic(key)
        progress = self._progress.get(topic.name) if topic is not None else None
        m = progress.search(payload) if progress is not None else None
        if m is not None:
            self.stats.progress[topic.name] = int(m.group(1))

    # --- introspection ----------------------------------------------------------------------------
    @property
    def current_path(self) -> Path | None:
        return self.paths[-1] if self._writer is not None else None

    def bytes_written(self) -> int:
        open_bytes = self._file.tell() if self._file is not None else 0
        return self.stats.bytes_closed + open_bytes

    # --- internals ----------------------------------------------------------------------------------
    def _topic(self, key: str) -> T.Topic | None:
        try:
            return self._topic_of_key[key]
        except KeyError:
            topic = next((t for t in self.topics if t.matches(key)), None)
            self._topic_of_key[key] = topic
            return topic

    def _should_rotate(self, now_ns: int) -> bool:
        if self.rotate_ns is not None and now_ns - self._file_start_ns >= self.rotate_ns:
            return True
        return self.rotate_bytes is not None and self._file.tell() >= self.rotate_bytes

    def _open(self, now_ns: int) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = self.out_dir / file_name(self.run_stamp, len(self.paths))
        self._file = open(path, "wb")
        self._writer = Writer(self._file, chunk_size=self.chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._channels.clear()
        self._schemas.clear()
        self._file_start_ns = now_ns
        self._last_flush_ns = now_ns
        self.paths.append(path)
        self.stats.files += 1

    def _register(self, key: str, topic: T.Topic) -> int:
        schema = self._schemas.get(topic.name)
        if schema is None:
            schema = self._writer.register_schema(name=topic.type.SCHEMA, encoding="jsonschema",
                                                  data=self._schema_cache[topic.name])
            self._schemas[topic.name] = schema
        channel = self._writer.register_channel(
            topic=key, message_encoding="json", schema_id=schema,
            metadata={"topic_name": topic.name, "schema_version": str(topic.type.VERSION)})
        self._channels[key] = channel
        return channel

    def _close(self) -> None:
        self._writer.finish()
        self._file.flush()
        self.stats.bytes_closed += self._file.tell()
        self._file.close()
        self._writer, self._file = None, None
        self._unflushed = 0
