"""Scenes for the granular simulator: a bed of one material, buried rigid objects, suggested rakes.

Pure library (json, math, numpy). Scenes live as JSON files in services/sim/scenes/:
    {"name", "description", "material", "packing" (null = material default),
     "bed": {"x_min", "x_max", "y_min", "y_max", "depth_m"},
     "objects": [{"type": "cylinder", "name", "x", "y", "radius", "top_depth_m"},
                 {"type": "box", "name", "x", "y", "width", "length", "yaw_deg", "top_depth_m"},
                 {"type": "prism", "name", "vertices": [[x, y], [x, y], [x, y]], "top_depth_m"}],
     "rakes": [{"name", "kind", "start": [x, y], "goal": [x, y], "mv", "cr", "av", "depth_m"}],
     "search_area": {"x_min", "x_max", "y_min", "y_max"}}
Coordinates are metres in the bed frame; depths are metres below the surface. An object is an
obstacle for a probe whose tip is deeper than the object's top.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

from services.sim.materials import Material, get_material

SCENES_DIR = Path(__file__).resolve().parent / "scenes"


class BuriedObject:
    """A rigid prism with a vertical axis: footprint in x-y, top at `top_depth_m`, bottom below the bed."""
    name: str
    top_depth_m: float

    def distance(self, x: float, y: float) -> float:
        """Distance from (x, y) to the footprint's boundary: positive outside, negative inside."""
        return self.closest_point(x, y)[2]

    def contains(self, x: float, y: float) -> bool:
        return self.distance(x, y) <= 0.0

    def closest_point(self, x: float, y: float) -> tuple[float, float, float]:
        """(cx, cy, signed distance) of the nearest boundary point."""
        raise NotImplementedError

    def ray_hit(self, ox: float, oy: float, dx: float, dy: float) -> float:
        """Distance along the unit ray (ox, oy) + t (dx, dy) to the footprint; 0 inside; inf if missed."""
        raise NotImplementedError

    @property
    def bounding_circle(self) -> tuple[float, float, float]:
        raise NotImplementedError

    def is_obstacle(self, probe_depth_m: float) -> bool:
        return self.top_depth_m < probe_depth_m

    def to_dict(self) -> dict:
        raise NotImplementedError


@dataclass
class Cylinder(BuriedObject):
    name: str
    x: float
    y: float
    radius: float
    top_depth_m: float = 0.0

    def closest_point(self, x, y):
        dx, dy = x - self.x, y - self.y
        r = math.hypot(dx, dy)
        if r < 1e-12:
            return self.x + self.radius, self.y, -self.radius
        return self.x + dx / r * self.radius, self.y + dy / r * self.radius, r - self.radius

    def ray_hit(self, ox, oy, dx, dy):
        fx, fy = ox - self.x, oy - self.y
        c = fx * fx + fy * fy - self.radius * self.radius
        if c <= 0.0:
            return 0.0
        b = fx * dx + fy * dy
        disc = b * b - c
        if disc < 0.0 or b > 0.0:
            return math.inf
        return -b - math.sqrt(disc)

    @property
    def bounding_circle(self):
        return self.x, self.y, self.radius

    def to_dict(self):
        return {"type": "cylinder", "name": self.name, "x": self.x, "y": self.y,
                "radius": self.radius, "top_depth_m": self.top_depth_m}


class ConvexPolygon(BuriedObject):
    """Convex footprint given by counter-clockwise vertices."""

    def _set_vertices(self, vertices: list[tuple[float, float]]) -> None:
        vs = [(float(a), float(b)) for a, b in vertices]
        area2 = sum(vs[i][0] * vs[(i + 1) % len(vs)][1] - vs[(i + 1) % len(vs)][0] * vs[i][1]
                    for i in range(len(vs)))
        if abs(area2) < 1e-12:
            raise ValueError(f"object {self.name!r}: degenerate polygon")
        if area2 < 0:
            vs.reverse()
        self._vs = vs
        cx = sum(v[0] for v in vs) / len(vs)
        cy = sum(v[1] for v in vs) / len(vs)
        self._bc = (cx, cy, max(math.hypot(v[0] - cx, v[1] - cy) for v in vs))

    @property
    def vertices(self) -> list[tuple[float, float]]:
        return list(self._vs)

    def closest_point(self, x, y):
        vs = self._vs
        n = len(vs)
        best = (math.inf, 0.0, 0.0)
        inside = True
        for i in range(n):
            ax, ay = vs[i]
            bx, by = vs[(i + 1) % n]
            ex, ey = bx - ax, by - ay
            # CCW polygon: a point is inside when it is left of every edge
            if ex * (y - ay) - ey * (x - ax) < 0.0:
                inside = False
            L2 = ex * ex + ey * ey
            t = min(1.0, max(0.0, ((x - ax) * ex + (y - ay) * ey) / L2))
            px, py = ax + t * ex, ay + t * ey
            d = math.hypot(x - px, y - py)
            if d < best[0]:
                best = (d, px, py)
        d, px, py = best
        return px, py, (-d if inside else d)

    def ray_hit(self, ox, oy, dx, dy):
        # Cyrus-Beck clipping of the ray against the convex polygon
        t_in, t_out = 0.0, math.inf
        vs = self._vs
        n = len(vs)
        for i in range(n):
            ax, ay = vs[i]
            bx, by = vs[(i + 1) % n]
            nx, ny = by - ay, -(bx - ax)          # outward normal of a CCW edge
            num = nx * (ox - ax) + ny * (oy - ay)  # > 0: origin outside this edge
            den = nx * dx + ny * dy
            if abs(den) < 1e-15:
                if num > 0.0:
                    return math.inf
                continue
            t = -num / den
            if den < 0.0:
                t_in = max(t_in, t)
            else:
                t_out = min(t_out, t)
            if t_in > t_out:
                return math.inf
        return t_in

    @property
    def bounding_circle(self):
        return self._bc


class Box(ConvexPolygon):
    def __init__(self, name: str, x: float, y: float, width: float, length: float,
                 yaw_deg: float = 0.0, top_depth_m: float = 0.0):
        self.name, self.x, self.y = name, float(x), float(y)
        self.width, self.length, self.yaw_deg = float(width), float(length), float(yaw_deg)
        self.top_depth_m = float(top_depth_m)
        c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
        hw, hl = width / 2, length / 2   # width along the box's x axis, length along its y axis
        corners = [(-hw, -hl), (hw, -hl), (hw, hl), (-hw, hl)]
        self._set_vertices([(x + c * a - s * b, y + s * a + c * b) for a, b in corners])

    def to_dict(self):
        return {"type": "box", "name": self.name, "x": self.x, "y": self.y, "width": self.width,
                "length": self.length, "yaw_deg": self.yaw_deg, "top_depth_m": self.top_depth_m}


class Prism(ConvexPolygon):
    """Triangular prism (the paper's triangular brick): three footprint vertices."""

    def __init__(self, name: str, vertices, top_depth_m: float = 0.0):
        if len(vertices) != 3:
            raise ValueError(f"prism {name!r} needs exactly 3 vertices")
        self.name, self.top_depth_m = name, float(top_depth_m)
        self._set_vertices(vertices)

    def to_dict(self):
        return {"type": "prism", "name": self.name, "vertices": [list(v) for v in self._vs],
                "top_depth_m": self.top_depth_m}


@dataclass(frozen=True)
class Bed:
    x_min: float
    x_max: float
    y_min: float
    y_max: float
    depth_m: float = 0.15

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return (self.x_min + margin <= x <= self.x_max - margin
                and self.y_min + margin <= y <= self.y_max - margin)

    def wall_distance(self, x: float, y: float) -> float:
        return min(x - self.x_min, self.x_max - x, y - self.y_min, self.y_max - y)

    def wall_ray_hit(self, ox: float, oy: float, dx: float, dy: float) -> float:
        if not self.contains(ox, oy):
            return 0.0
        t = math.inf
        if dx > 1e-15:
            t = min(t, (self.x_max - ox) / dx)
        elif dx < -1e-15:
            t = min(t, (self.x_min - ox) / dx)
        if dy > 1e-15:
            t = min(t, (self.y_max - oy) / dy)
        elif dy < -1e-15:
            t = min(t, (self.y_min - oy) / dy)
        return t


@dataclass(frozen=True)
class RakeSpec:
    name: str
    kind: str
    start: tuple[float, float]
    goal: tuple[float, float]
    mv: float = 0.2
    cr: float = 0.02
    av: float = 0.01
    depth_m: float = 0.04


@dataclass
class Scene:
    name: str
    material: Material
    bed: Bed
    objects: list[BuriedObject] = field(default_factory=list)
    packing: float | None = None
    rakes: list[RakeSpec] = field(default_factory=list)
    search_area: dict | None = None
    description: str = ""

    @property
    def packing_fraction(self) -> float:
        return self.material.packing if self.packing is None else self.packing

    def rake(self, name: str | None = None) -> RakeSpec:
        """A suggested rake by name (the first one if name is None)."""
        if not self.rakes:
            raise ValueError(f"scene {self.name!r} has no suggested rake")
        if name is None:
            return self.rakes[0]
        for r in self.rakes:
            if r.name == name:
                return r
        raise ValueError(f"scene {self.name!r} has no rake {name!r}; known: "
                         f"{', '.join(r.name for r in self.rakes)}")

    def with_material(self, material: str, packing: float | None = None) -> "Scene":
        """The same bed and objects filled with another material (e.g. a calibration container)."""
        return replace(self, material=get_material(material), packing=packing,
                       name=f"{self.name}[{material}]")

    def object(self, name: str) -> BuriedObject:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(name)


# A scene file is input: every number must be finite and in range, or the physics overflows, divides
# by zero or allocates a grid for a kilometre-wide bed (found by tests/unit/test_fuzz_scene.py).
MAX_BED_SIDE_M = 2.0


def _num(value, what: str, lo: float = -math.inf, hi: float = math.inf, *, open_lo: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{what} must be a number, got {value!r}"[:120])
    v = float(value)
    if not math.isfinite(v) or v > hi or v < lo or (open_lo and v == lo):
        raise ValueError(f"{what} = {value!r} is out of range"[:120])
    return v


def _name(value, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} must be a non-empty string, got {value!r}"[:120])
    return value


def _xy(value, what: str) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ValueError(f"{what} must be [x, y], got {value!r}"[:120])
    return _num(value[0], f"{what}[0]"), _num(value[1], f"{what}[1]")


def object_from_dict(d: dict) -> BuriedObject:
    kind = d.get("type")
    name = _name(d.get("name"), "object name")
    top = _num(d.get("top_depth_m", 0.0), f"object {name!r} top_depth_m")
    if kind == "cylinder":
        return Cylinder(name, _num(d["x"], "x"), _num(d["y"], "y"),
                        _num(d["radius"], f"object {name!r} radius", 0.0, MAX_BED_SIDE_M, open_lo=True), top)
    if kind == "box":
        return Box(name, _num(d["x"], "x"), _num(d["y"], "y"),
                   _num(d["width"], f"object {name!r} width", 0.0, MAX_BED_SIDE_M, open_lo=True),
                   _num(d["length"], f"object {name!r} length", 0.0, MAX_BED_SIDE_M, open_lo=True),
                   _num(d.get("yaw_deg", 0.0), f"object {name!r} yaw_deg"), top)
    if kind == "prism":
        vertices = d["vertices"]
        if not isinstance(vertices, list):
            raise ValueError(f"prism {name!r}: vertices must be a list")
        return Prism(name, [_xy(v, f"object {name!r} vertex") for v in vertices], top)
    raise ValueError(f"unknown object type {kind!r}"[:120])


def _rake_from_dict(r: dict) -> RakeSpec:
    name = _name(r["name"], "rake name")
    if r["kind"] not in ("spiral", "linear"):
        raise ValueError(f"rake {name!r}: kind must be spiral or linear, got {r['kind']!r}"[:120])
    return RakeSpec(name, r["kind"], _xy(r["start"], f"rake {name!r} start"), _xy(r["goal"], f"rake {name!r} goal"),
                    _num(r.get("mv", 0.2), f"rake {name!r} mv", 0.0, 1.0, open_lo=True),
                    _num(r.get("cr", 0.02), f"rake {name!r} cr", 0.0, MAX_BED_SIDE_M, open_lo=True),
                    _num(r.get("av", 0.01), f"rake {name!r} av", 0.0, MAX_BED_SIDE_M, open_lo=True),
                    _num(r.get("depth_m", 0.04), f"rake {name!r} depth_m", 0.0, 1.0, open_lo=True))


def scene_from_dict(d: dict) -> Scene:
    """A Scene from its JSON document; ValueError (one line) if it is not a usable scene."""
    try:
        return _scene_from_dict(d)
    except ValueError:
        raise
    except (KeyError, TypeError, AttributeError, IndexError) as exc:    # wrong shape somewhere
        raise ValueError(f"not a valid scene ({type(exc).__name__}: {exc})"[:200]) from None


def _scene_from_dict(d: dict) -> Scene:
    b = d["bed"]
    bed = Bed(_num(b["x_min"], "bed x_min"), _num(b["x_max"], "bed x_max"), _num(b["y_min"], "bed y_min"),
              _num(b["y_max"], "bed y_max"), _num(b.get("depth_m", 0.15), "bed depth_m", 0.0, 1.0, open_lo=True))
    for lo, hi, axis in ((bed.x_min, bed.x_max, "x"), (bed.y_min, bed.y_max, "y")):
        if not 0.0 < hi - lo <= MAX_BED_SIDE_M:
            raise ValueError(f"bed {axis} extent must be in (0, {MAX_BED_SIDE_M:g}] m, got {hi - lo:g}")
    packing = d.get("packing")
    if packing is not None:
        packing = _num(packing, "packing", 0.0, 1.0, open_lo=True)
    search_area = d.get("search_area")
    if search_area is not None:
        search_area = {k: _num(search_area[k], f"search_area {k}") for k in ("x_min", "x_max", "y_min", "y_max")}
    return Scene(name=_name(d["name"], "scene name"), material=get_material(d["material"]), bed=bed,
                 objects=[object_from_dict(o) for o in d.get("objects", [])],
                 packing=packing, rakes=[_rake_from_dict(r) for r in d.get("rakes", [])],
                 search_area=search_area, description=str(d.get("description", "")))


def list_scenes() -> list[str]:
    return sorted(p.stem for p in SCENES_DIR.glob("*.json"))


def load_scene(name_or_path: str | Path) -> Scene:
    """Load a scene by its name (a file in services/sim/scenes/) or by a path to a JSON file."""
    p = Path(name_or_path)
    if not p.suffix:
        p = SCENES_DIR / f"{name_or_path}.json"
    if not p.is_file():
        raise FileNotFoundError(f"no scene {str(name_or_path)!r}; known: {', '.join(list_scenes())}")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (ValueError, OSError) as exc:          # JSONDecodeError, UnicodeDecodeError are ValueErrors
        raise ValueError(f"{p}: not a readable scene file ({exc})"[:200]) from None
    return scene_from_dict(doc)
