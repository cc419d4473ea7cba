"""Zenoh edge of `kinestream kinematics`: subscribe, run the `Loop`, publish.

Subscriptions (site-wide; beds outside this worker's share are ignored by the engine): every
fusion worker's segment bundles (`keys.data_any(site, "segment")`), every bed's calibrations
(`keys.bed_calibration`: a new static calibration resets the functional estimate) and session
commands (`keys.session_command`: stop publishes the analytics summary). Zenoh callbacks only
enqueue; one thread runs the loop, so the pure core needs no locks.
"""

from __future__ import annotations

import logging
import threading

import zenoh

from runtime.service import Inbox, Publishers, tune_gc
from schemas import keys
from services.kinematics.engine import Engine
from services.kinematics.loop import Loop
from services.kinematics.settings import KinematicsSettings

log = logging.getLogger("kinestream.kinematics")


def main(conf: zenoh.Config, settings: KinematicsSettings, *, stop: threading.Event) -> int:
    """Run until `stop` is set (SIGINT/SIGTERM in `app.run`)."""
    site = settings.site
    inbox = Inbox(settings.max_queue)  # bounded; what it refuses is a problem in status
    with zenoh.open(conf) as session:
        pubs = Publishers(session, log=log)
        loop = Loop(Engine(settings), inbox, pubs.put_all)
        subs = [
            session.declare_subscriber(keys.data_any(site, "segment"), inbox.callback("segment")),
            session.declare_subscriber(
                keys.bed_leaf_any(site, "calibration"), inbox.callback("calibration")
            ),
            session.declare_subscriber(
                keys.bed_leaf_any(site, "command"), inbox.callback("command")
            ),
        ]
        log.info(
            "kinematics %s on site %s (worker %d/%d, beds %s)",
            settings.instance,
            site,
            settings.worker,
            settings.workers,
            ",".join(settings.beds) or "all",
        )
        print(f"kinematics ready on site {site}", flush=True)
        tune_gc()
        while not stop.is_set():
            loop.dropped = inbox.dropped
            loop.step()
        for sub in subs:
            sub.undeclare()
        loop.flush()  # a gathered round goes out before the publishers close
        pubs.close()
    return 0
