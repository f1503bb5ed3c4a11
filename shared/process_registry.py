"""Reads deploy/processes.toml, the one process registry (see that file for the meaning of fields)."""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_REGISTRY = REPO_ROOT / "deploy" / "processes.toml"


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    module: str                         # python module with `main(argv) -> int`
    profiles: tuple[str, ...]
    segment: str = "rover"
    restart: str = "always"
    max_restarts: int = 5
    restart_window_s: float = 60.0
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 8.0
    watchdog_s: float = 6.0
    startup_grace_s: float = 15.0
    args: tuple[str, ...] = ()
    profile_args: dict[str, tuple[str, ...]] = field(default_factory=dict)
    description: str = ""

    def args_for(self, profile: str) -> list[str]:
        return list(self.args) + list(self.profile_args.get(profile, ()))


@dataclass(frozen=True)
class RouterSpec:
    name: str
    port: int
    config: str


@dataclass(frozen=True)
class Profile:
    name: str
    clock: str
    routers: tuple[str, ...]
    description: str = ""
    auth: bool = False                  # routers admit only sessions with credentials (shared/credentials.py)


@dataclass(frozen=True)
class Registry:
    profiles: dict[str, Profile]
    routers: dict[str, RouterSpec]
    processes: tuple[ProcessSpec, ...]
    path: Path

    def for_profile(self, profile: str) -> list[ProcessSpec]:
        if profile not in self.profiles:
            raise KeyError(f"unknown profile {profile!r}; known: {sorted(self.profiles)}")
        return [p for p in self.processes if profile in p.profiles]

    def process(self, name: str) -> ProcessSpec:
        for p in self.processes:
            if p.name == name:
                return p
        raise KeyError(f"unknown service {name!r}; known: {[p.name for p in self.processes]}")


def load_registry(path: str | Path = DEFAULT_REGISTRY) -> Registry:
    path = Path(path)
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    defaults = data.get("defaults", {})
    profiles = {name: Profile(name, p.get("clock", "wall"), tuple(p.get("routers", ())), p.get("description", ""),
                              bool(p.get("auth", False)))
                for name, p in data.get("profiles", {}).items()}
    routers = {name: RouterSpec(name, int(r["port"]), r.get("config", ""))
               for name, r in data.get("routers", {}).items()}
    procs = []
    for raw in data.get("process", []):
        merged = {**defaults, **raw}
        merged["profiles"] = tuple(merged.get("profiles", ()))
        merged["args"] = tuple(merged.get("args", ()))
        merged["profile_args"] = {k: tuple(v) for k, v in merged.get("profile_args", {}).items()}
        unknown = set(merged) - set(ProcessSpec.__dataclass_fields__)
        if unknown:
            raise ValueError(f"{path}: process {raw.get('name')}: unknown fields {sorted(unknown)}")
        spec = ProcessSpec(**merged)
        if spec.restart not in ("always", "on-failure", "never"):
            raise ValueError(f"{path}: process {spec.name}: bad restart policy {spec.restart!r}")
        for prof in spec.profiles:
            if prof not in profiles:
                raise ValueError(f"{path}: process {spec.name}: unknown profile {prof!r}")
        procs.append(spec)
    names = [p.name for p in procs]
    if len(names) != len(set(names)):
        raise ValueError(f"{path}: duplicate process names")
    return Registry(profiles, routers, tuple(procs), path)
