"""A Zenoh router in a Python process (the embedded default on one machine).

Listens on tcp/127.0.0.1:PORT only, multicast and gossip scouting off. With a dictionary file,
admits only sessions presenting a listed user/password; with `acl`, each of them may do only what
its role may (shared/acl.py, generated from shared/topics.py). On a real deployment a stock zenohd can
take its place with deploy/zenoh/rover_router.json5 (same endpoints, same rules).
"""
from __future__ import annotations

import logging
import signal
import threading

from shared.bus import open_session
from shared.zenoh_config import load_config_file, router_config

log = logging.getLogger("grains.router")


def run_router(port: int, *, name: str = "rover", dictionary_file: str | None = None,
               config_file: str | None = None, acl: bool = False) -> int:
    logging.basicConfig(level="INFO", format=f"%(asctime)s router_{name} %(levelname)s %(message)s")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if config_file:
        cfg = load_config_file(config_file)
        if dictionary_file:
            cfg["transport"] = {"auth": {"usrpwd": {"dictionary_file": dictionary_file}}}
    else:
        from shared.acl import access_control
        cfg = router_config(port, dictionary_file=dictionary_file,
                            access_control=access_control(name) if acl else None)
    session = open_session(cfg, retry_s=0)
    log.info("router %s listening on %s%s", name, cfg["listen"]["endpoints"],
             ", access control on" if cfg.get("access_control") else "")
    _watch_parent(stop)
    stop.wait()
    session.close()
    return 0


def _watch_parent(stop: threading.Event) -> None:
    from shared.lifecycle import watch_parent
    watch_parent(stop)
