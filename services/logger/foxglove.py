"""Foxglove views of logged messages (pure): well-known Foxglove schemas next to the raw channels.

Foxglove's built-in panels understand a channel when its schema is named after one of Foxglove's
well-known types with encoding "jsonschema" (the name is what the app matches; the schema data
describes the JSON). The logger keeps the raw JSON-schema channel of every key (what
shared/bag.py and the replays read) and adds, for four of them, a derived channel:
  rover/explorer/map  -> /foxglove/map           foxglove.Grid        mean and variance (float32)
                      -> /foxglove/map_outlines  foxglove.SceneUpdate outlines as line loops
  sim/truth/scene     -> /foxglove/objects       foxglove.SceneUpdate the buried objects (truth)
  rover/arm/state     -> /foxglove/probe         foxglove.PoseInFrame the probe tip, at most PROBE_HZ
Frame "bed": x, y on the bed (m), z up from the surface (buried = negative). The schemas below are
the subset of Foxglove's definitions (foxglove-sdk schemas/jsonschema) these messages use, with
the same field names and types; `tests/unit/test_foxglove_bag.py` validates every derived message
against the schema stored in the bag.
"""
from __future__ import annotations

import base64
import json
import math
import re
import struct

PROBE_HZ = 20.0                 # the pose is for the 3D panel; the raw 100 Hz state stays in the bag
OBJECT_HEIGHT_M = 0.10          # the sim's objects are 2D footprints under a top depth: drawn this tall
FRAME = "bed"
_STAMP = re.compile(rb'"stamp_ns":(-?\d+)')

_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
         "required": ["sec", "nsec"]}
_DURATION = {"type": "object", "properties": {"sec": {"type": "integer"},
                                              "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _xyz(*names):
    return {"type": "object", "properties": {n: {"type": "number"} for n in names}, "required": list(names)}


_POSE = {"type": "object", "properties": {"position": _xyz("x", "y", "z"), "orientation": _xyz("x", "y", "z", "w")},
         "required": ["position", "orientation"]}
_COLOR = _xyz("r", "g", "b", "a")
_CUBE = {"type": "object", "properties": {"pose": _POSE, "size": _xyz("x", "y", "z"), "color": _COLOR},
         "required": ["pose", "size", "color"]}
_CYLINDER = {"type": "object", "properties": {"pose": _POSE, "size": _xyz("x", "y", "z"),
                                              "bottom_scale": {"type": "number"}, "top_scale": {"type": "number"},
                                              "color": _COLOR},
             "required": ["pose", "size", "bottom_scale", "top_scale", "color"]}
_LINE = {"type": "object", "properties": {
    "type": {"enum": [0, 1, 2]},            # LINE_STRIP, LINE_LOOP, LINE_LIST
    "pose": _POSE, "thickness": {"type": "number"}, "scale_invariant": {"type": "boolean"},
    "points": {"type": "array", "items": _xyz("x", "y", "z")}, "color": _COLOR,
    "colors": {"type": "array", "items": _COLOR}, "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}},
    "required": ["type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"]}
_ENTITY = {"type": "object", "properties": {
    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _DURATION,
    "frame_locked": {"type": "boolean"},
    "metadata": {"type": "array", "items": {"type": "object", "properties": {"key": {"type": "string"},
                                                                             "value": {"type": "string"}},
                                            "required": ["key", "value"]}},
    "arrows": {"type": "array"}, "cubes": {"type": "array", "items": _CUBE}, "spheres": {"type": "array"},
    "cylinders": {"type": "array", "items": _CYLINDER}, "lines": {"type": "array", "items": _LINE},
    "triangles": {"type": "array"}, "texts": {"type": "array"}, "models": {"type": "array"}},
    "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows", "cubes",
                 "spheres", "cylinders", "lines", "triangles", "texts", "models"]}

SCHEMAS: dict[str, dict] = {
    "foxglove.Grid": {"title": "foxglove.Grid", "type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE,
        "column_count": {"type": "integer", "minimum": 0}, "cell_size": _xyz("x", "y"),
        "row_stride": {"type": "integer", "minimum": 0}, "cell_stride": {"type": "integer", "minimum": 0},
        "fields": {"type": "array", "items": {"type": "object", "properties": {
            "name": {"type": "string"}, "offset": {"type": "integer", "minimum": 0},
            "type": {"enum": list(range(9))}}, "required": ["name", "offset", "type"]}},   # 7 = FLOAT32
        "data": {"type": "string", "contentEncoding": "base64"}},
        "required": ["timestamp", "frame_id", "pose", "column_count", "cell_size", "row_stride", "cell_stride",
                     "fields", "data"]},
    "foxglove.SceneUpdate": {"title": "foxglove.SceneUpdate", "type": "object", "properties": {
        "deletions": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "type": {"enum": [0, 1]}, "id": {"type": "string"}},
            "required": ["timestamp", "type", "id"]}},
        "entities": {"type": "array", "items": _ENTITY}}, "required": ["deletions", "entities"]},
    "foxglove.PoseInFrame": {"title": "foxglove.PoseInFrame", "type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
        "required": ["timestamp", "frame_id", "pose"]},
}
CHANNELS = {"/foxglove/map": "foxglove.Grid", "/foxglove/map_outlines": "foxglove.SceneUpdate",
            "/foxglove/objects": "foxglove.SceneUpdate", "/foxglove/probe": "foxglove.PoseInFrame"}
SOURCES = {"map", "scene", "probe_state"}        # registry topics with a Foxglove view


def schema_bytes(name: str) -> bytes:
    return json.dumps({"$schema": "https://json-schema.org/draft/2020-12/schema", **SCHEMAS[name]},
                      separators=(",", ":")).encode()


def _time(ns: int) -> dict:
    ns = max(0, int(ns))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(x=0.0, y=0.0, z=0.0, yaw=0.0) -> dict:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def _entity(stamp_ns: int, eid: str, **prims) -> dict:
    e = {"timestamp": _time(stamp_ns), "frame_id": FRAME, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
         "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
         "lines": [], "triangles": [], "texts": [], "models": []}
    e.update(prims)
    return e


def _loop(points, z: float, color: dict, thickness: float = 0.004) -> dict:
    return {"type": 1, "pose": _pose(), "thickness": thickness, "scale_invariant": False,
            "points": [{"x": float(x), "y": float(y), "z": z} for x, y in points], "color": color,
            "colors": [], "indices": []}


def _replace_all(stamp_ns: int, entities: list[dict]) -> dict:
    """A SceneUpdate that replaces everything on its channel (a new scene, a new map)."""
    return {"deletions": [{"timestamp": _time(stamp_ns), "type": 1, "id": ""}], "entities": entities}


def map_grid(msg: dict) -> dict:
    data = b"".join(struct.pack("<ff", m, v) for m, v in zip(msg["mean"], msg["var"]))
    return {"timestamp": _time(msg["header"]["stamp_ns"]), "frame_id": FRAME, "pose": _pose(msg["x0"], msg["y0"]),
            "column_count": msg["nx"], "cell_size": {"x": msg["dx"], "y": msg["dx"]},
            "row_stride": msg["nx"] * 8, "cell_stride": 8,
            "fields": [{"name": "mean", "offset": 0, "type": 7}, {"name": "variance", "offset": 4, "type": 7}],
            "data": base64.b64encode(data).decode()}


def map_outlines(msg: dict) -> dict:
    stamp = msg["header"]["stamp_ns"]
    red = {"r": 1.0, "g": 0.1, "b": 0.1, "a": 1.0}
    return _replace_all(stamp, [_entity(stamp, f"outline{i}", lines=[_loop(o, 0.002, red)])
                                for i, o in enumerate(msg.get("outlines", [])) if o])


def scene_objects(msg: dict) -> dict:
    stamp = msg["header"]["stamp_ns"]
    grey = {"r": 0.6, "g": 0.55, "b": 0.5, "a": 0.8}
    out = []
    for o in msg.get("objects", []):
        top = -float(o.get("top_depth_m", 0.0))
        zc = top - OBJECT_HEIGHT_M / 2
        meta = [{"key": "type", "value": str(o.get("type"))}, {"key": "top_depth_m", "value": str(-top)}]
        name = str(o.get("name", f"object{len(out)}"))
        if o.get("type") == "cylinder":
            d = 2 * float(o["radius"])
            out.append(_entity(stamp, name, metadata=meta, cylinders=[{
                "pose": _pose(o["x"], o["y"], zc), "size": {"x": d, "y": d, "z": OBJECT_HEIGHT_M},
                "bottom_scale": 1.0, "top_scale": 1.0, "color": grey}]))
        elif o.get("type") == "box":
            out.append(_entity(stamp, name, metadata=meta, cubes=[{
                "pose": _pose(o["x"], o["y"], zc, math.radians(o.get("yaw_deg", 0.0))),
                "size": {"x": o["width"], "y": o["length"], "z": OBJECT_HEIGHT_M}, "color": grey}]))
        elif o.get("vertices"):
            out.append(_entity(stamp, name, metadata=meta, lines=[_loop(o["vertices"], top, grey, 0.006)]))
    return _replace_all(stamp, out)


def probe_pose(msg: dict) -> dict:
    return {"timestamp": _time(msg["header"]["stamp_ns"]), "frame_id": FRAME,
            "pose": _pose(msg["x"], msg["y"], msg["z"])}


class FoxgloveView:
    """Derived (channel, schema name, payload) records for one logged message; decimates the probe.
    The `views` a shared.mcap_writer.McapRecorder writes beside the registry's channels."""
    sources = SOURCES
    schema_bytes = staticmethod(schema_bytes)

    def __init__(self, probe_hz: float = PROBE_HZ):
        self.probe_period_ns = int(1e9 / probe_hz)
        self._last_probe_ns: int | None = None

    def derive(self, topic_name: str, payload: bytes) -> list[tuple[str, str, bytes]]:
        if topic_name not in SOURCES:
            return []
        if topic_name == "probe_state":
            # decimate before decoding: the writer thread sees the whole 100 Hz stream
            m = _STAMP.search(payload)
            if m is not None and self._last_probe_ns is not None \
                    and 0 <= int(m.group(1)) - self._last_probe_ns < self.probe_period_ns:
                return []
        try:
            msg = json.loads(payload)
            if topic_name == "probe_state":
                self._last_probe_ns = msg["header"]["stamp_ns"]
                out = [("/foxglove/probe", probe_pose(msg))]
            elif topic_name == "map":
                out = [("/foxglove/map", map_grid(msg)), ("/foxglove/map_outlines", map_outlines(msg))]
            else:
                out = [("/foxglove/objects", scene_objects(msg))]
        except (ValueError, KeyError, TypeError):
            return []       # the raw record is kept; a view of a malformed one is not
        return [(ch, CHANNELS[ch], json.dumps(body, separators=(",", ":")).encode()) for ch, body in out]
