"""The kinematics service's logic without Zenoh: (key, payload) in, (key, payload) out.

`Engine` routes segment batches to one `BedKinematics` per bed of this worker, and on `tick`
decides samples that waited too long, publishes live analytics, attempts the functional
calibration, reports health and closes idle sessions. The edge (`service.py`) only subscribes,
calls these methods and puts what they return.
"""

from __future__ import annotations

import logging

import numpy as np

from schemas import bundles, keys
from schemas.batches import JOINT, SEGMENT
from schemas.bundles import BundleWriter
from schemas.errors import KinestreamError
from schemas.messages import Calibration, KinematicsHealth, SessionCommand, from_bytes
from services.kinematics.functional import FunctionalParams
from services.kinematics.pipeline import BedKinematics, Params
from services.kinematics.settings import KinematicsSettings

log = logging.getLogger("kinestream.kinematics")

Out = list[tuple[str, bytes]]
MAX_ROUTES = 100_000  # beds remembered as this worker's or not (ids come from the network)


class Engine:
    """All beds of one kinematics process. `settings` the service settings."""

    def __init__(self, settings: KinematicsSettings) -> None:
        self.settings = settings
        self.site = settings.site
        self.params = Params(
            stale_ms=settings.stale_ms,
            tolerance_ms=settings.tolerance_ms,
            max_wait_ms=settings.max_wait_ms,
            functional=settings.functional,
            functional_params=FunctionalParams(),
        )
        self.beds: dict[str, BedKinematics] = {}
        self.decode_errors = 0
        self.invalid = 0
        self.queue_dropped = 0  # the edge's count of input it could not queue
        self.analytics_shed = 0
        self._open: set[str] = set()  # beds with data since their last summary
        self._dirty: set[str] = set()  # beds with samples since the last live analytics
        self._next = {"analytics": 0, "health": 0}
        self._mine: dict[str, bool] = {}  # bed -> whether this worker computes it
        self._joint_key = keys.data(self.site, "joint", settings.instance)

    def accepts(self, bed: str) -> bool:
        s = self.settings
        if s.beds and bed not in s.beds:
            return False
        return s.owns(bed)

    def _bed(self, bed: str) -> BedKinematics:
        b = self.beds.get(bed)
        if b is None:
            b = self.beds[bed] = BedKinematics(site=self.site, bed=bed, params=self.params)
        return b

    # --- inputs ----------------------------------------------------------------------------
    def on_segments(self, payload: bytes, *, now_ns: int) -> None:
        """A fusion bundle of segment streams (`keys.data(site, "segment", ...)`), queued until
        `process`. A bad bundle is counted and dropped whole; other beds' streams skipped."""
        try:
            streams = bundles.decode(payload)
        except KinestreamError as err:
            self.decode_errors += 1
            log.debug("bad segment bundle: %s", err)
            return
        for s in streams:
            if s.kind is not SEGMENT:
                self.decode_errors += 1
                continue
            mine = self._mine.get(s.owner)
            if mine is None:
                mine = self.accepts(s.owner)
                if len(self._mine) < MAX_ROUTES:
                    self._mine[s.owner] = mine
            if mine:
                self._push(s.owner, s.name, s.samples, now_ns)

    def _push(self, bed: str, segment: str, batch: np.ndarray, now_ns: int) -> None:
        q = batch["quat"]
        n2 = np.einsum("ij,ij->i", q, q)  # NaN for NaN or infinity: compares False below
        ok = (n2 > 0.81) & (n2 < 1.21)
        if not ok.all():
            # Fusion publishes unit quaternions; anything else (from anyone else on the bus)
            # is no rotation and would poison the alignment and the functional calibration.
            self.invalid += int((~ok).sum())
            batch = batch[ok]
            if not len(batch):
                return
        self._open.add(bed)
        self._dirty.add(bed)
        self._bed(bed).push(segment, batch, now_ns=now_ns)

    def process(self, *, now_ns: int) -> Out:
        """Joint-angle batches of everything pushed since the last call (and timeouts)."""
        w = BundleWriter()
        for bed, b in self.beds.items():
            for jid, x in b.process(now_ns=now_ns):
                w.add(JOINT, bed, jid, x)
        return [(self._joint_key, w.finish())] if len(w) else []

    def on_calibration(self, key: str, payload: bytes) -> None:
        """A calibration result: a new static one resets the bed's functional estimate."""
        try:
            bed = keys.parse(key)["bed"]
            cal = from_bytes(Calibration, payload)
        except (KinestreamError, ValueError, KeyError):
            self.decode_errors += 1
            return
        if self.accepts(bed) and cal.method == "static" and cal.ok:
            self._bed(bed).on_calibration(cal)

    def on_command(self, key: str, payload: bytes, *, now_ns: int) -> Out:
        """A `SessionCommand`: stop publishes the analytics summary; start resets analytics."""
        try:
            bed = keys.parse(key)["bed"]
            cmd = from_bytes(SessionCommand, payload)
        except (KinestreamError, ValueError, KeyError):
            self.decode_errors += 1
            return []
        if not self.accepts(bed) or bed not in self.beds:
            return []
        if cmd.action == "stop":
            return self._summary(bed, now_ns=now_ns)
        self.beds[bed].reset_session()
        return []

    # --- periodic --------------------------------------------------------------------------
    def tick(self, *, now_ns: int, behind: bool = False) -> Out:
        """Timeouts, live analytics, functional calibration, idle sessions and health.
        `behind`: the input queue is backing up, so live analytics wait (counted as shed)."""
        s = self.settings
        out = self.process(now_ns=now_ns)
        out += self._functional(now_ns=now_ns)
        if now_ns >= self._next["analytics"]:
            self._next["analytics"] = now_ns + int(s.analytics_period_s * 1e9)
            if behind:
                self.analytics_shed += len(self._dirty)
            else:
                for bed in sorted(self._dirty):
                    out += self._analytics(bed)
            self._dirty.clear()
        idle_ns = int(s.idle_summary_s * 1e9)
        for bed in sorted(self._open):
            if now_ns - self.beds[bed].last_data_ns > idle_ns:
                out += self._summary(bed, now_ns=now_ns)
        if now_ns >= self._next["health"]:
            self._next["health"] = now_ns + int(s.health_interval_s * 1e9)
            out.append((keys.health(self.site, "kinematics", s.instance), self.health(now_ns)))
        return out

    def _functional(self, *, now_ns: int) -> Out:
        """Functional calibration attempts: every tick for joints that completed a repetition
        (an accepted estimate goes out at once). Refusals are logged at debug level only."""
        # Only when a repetition completed (data, not the wall clock), so that a replay at any
        # speed estimates from the same repetitions and corrects the same samples.
        out: Out = []
        for bed, b in self.beds.items():
            for cal in b.try_functional(news_only=True):
                what = "accepted" if cal.ok else "withdrawn (the static frames apply again)"
                log.info("bed %s: functional calibration %s", bed, what)
                out.append((keys.bed_calibration(self.site, bed), cal.to_bytes()))
            for jid, reason in b.refusals:
                log.debug("bed %s: functional calibration of %s refused: %s", bed, jid, reason)
        return out

    def health(self, now_ns: int) -> bytes:
        beds = self.beds.values()
        return KinematicsHealth(
            site=self.site,
            instance=self.settings.instance,
            t_ns=now_ns,
            segments_in=sum(b.segments_in for b in beds),
            angles_out=sum(b.angles_out for b in beds),
            stale_skipped=sum(b.stale_skipped for b in beds),
            decode_errors=self.decode_errors,
            invalid=self.invalid,
            queue_dropped=self.queue_dropped,
            analytics_shed=self.analytics_shed,
        ).to_bytes()

    # --- outputs ---------------------------------------------------------------------------
    def _joints(self, bed: str, batches: list) -> Out:
        w = BundleWriter()
        for jid, x in batches:
            w.add(JOINT, bed, jid, x)
        return [(self._joint_key, w.finish())] if len(w) else []

    def _analytics(self, bed: str) -> Out:
        key = keys.bed_analytics(self.site, bed)
        return [(key, a.to_bytes()) for a in self.beds[bed].analytics()]

    def _summary(self, bed: str, *, now_ns: int) -> Out:
        """End of a session: everything pending decided, final analytics out, analytics reset."""
        b = self.beds[bed]
        out = self._joints(bed, b.process(now_ns=now_ns, flush=True))
        out += self._analytics(bed)
        b.reset_session()
        self._open.discard(bed)
        self._dirty.discard(bed)
        log.info("bed %s: session summary published", bed)
        return out
