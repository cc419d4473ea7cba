"""The ingest edge: a UDP socket in, Zenoh batches out (the logic lives in the pure modules)."""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import struct
import sys
import threading
import time

import zenoh

from schemas import keys
from schemas.config import ClinicConfig, load_clinic_config
from schemas.messages import UnitStatus
from services.ingest.batcher import DrainPolicy, bundle
from services.ingest.health import IngestStats, RejectLog, socket_drops
from services.ingest.protocol import IngestError, parse_datagrams
from services.ingest.settings import IngestSettings
from services.ingest.sources import SourceFilter, allowed_units
from services.ingest.tracker import TrackerSet

log = logging.getLogger("kinestream.ingest")

# Kernel receive timestamps (Linux SO_TIMESTAMPNS, also its SCM type; Python does not name
# it): a datagram's t_host_ns is when it reached the host, not when the loop read it, so the
# batching window and scheduling delays do not blur the host clock fusion aligns units to.
SO_TIMESTAMPNS = 35 if sys.platform == "linux" else None
_TIMESPEC = struct.Struct("qq")
_CMSG_SPACE = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0


def enable_timestamps(sock: socket.socket) -> bool:
    """Ask the kernel to timestamp every datagram received on `sock`; whether it will."""
    if SO_TIMESTAMPNS is None or not _CMSG_SPACE:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def open_socket(settings: IngestSettings) -> tuple[socket.socket, int]:
    """A non-blocking UDP socket bound to host:port; returns it and the effective SO_RCVBUF
    (Linux reports twice the usable size and caps requests at net.core.rmem_max)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if settings.reuse_port:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, settings.rcvbuf)
    force = getattr(socket, "SO_RCVBUFFORCE", None)
    if force is not None and sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) < settings.rcvbuf:
        with contextlib.suppress(OSError):  # beyond rmem_max: needs CAP_NET_ADMIN
            sock.setsockopt(socket.SOL_SOCKET, force, settings.rcvbuf)
    try:
        sock.bind((settings.host, settings.port))
    except OSError as err:
        sock.close()
        raise IngestError(f"cannot bind udp {settings.host}:{settings.port}: {err}") from None
    sock.setblocking(False)
    return sock, sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


class Ingest:
    """Receive state of one process: trackers, statistics, cached publishers."""

    def __init__(
        self,
        session: zenoh.Session,
        settings: IngestSettings,
        *,
        inode: int = 0,
        clinic: ClinicConfig | None = None,
        kernel_timestamps: bool = False,
    ) -> None:
        self.session, self.settings, self.site = session, settings, settings.site
        self.kernel_timestamps = kernel_timestamps  # the socket's datagrams carry SO_TIMESTAMPNS
        self.policy = DrainPolicy(
            flush_ms=settings.flush_ms, batch_ms=settings.batch_ms, max_datagrams=settings.max_drain
        )
        if clinic is None and settings.allow_units == "assigned" and settings.config is not None:
            clinic = load_clinic_config(settings.config)
        self.trackers = TrackerSet(
            window=settings.window,
            max_sensors=settings.max_sensors,
            evict_idle_s=settings.evict_idle_s,
            allow_units=allowed_units(settings.allow_units, clinic=clinic),
        )
        self.sources = (
            SourceFilter(settings.allow_sources) if settings.allow_sources is not None else None
        )
        self.stats = IngestStats()
        self.rejects = RejectLog(period_s=settings.reject_log_period_s)
        self._cc = (
            zenoh.CongestionControl.BLOCK
            if settings.block_on_congestion
            else zenoh.CongestionControl.DROP
        )
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._data_key = keys.data(self.site, "raw", settings.instance)
        self.inode = inode  # of the UDP socket, for the kernel's drop counter (0: none)
        self._drops_base = socket_drops(inode) if inode else -1
        self._drops_logged = 0
        self._evicted_logged = self._resyncs_logged = 0
        self.started = time.monotonic()

    def put(self, key: str, payload: bytes) -> None:
        """Publish, declaring the key's publisher once; a failure is counted, never raised."""
        try:
            pub = self._pubs.get(key)
            if pub is None:
                pub = self._pubs[key] = self.session.declare_publisher(
                    key, congestion_control=self._cc
                )
            pub.put(payload)
        except Exception as err:
            self.stats.publish_errors += 1
            log.warning("publish on %s failed: %s", key, err)

    def drain(self, sock: socket.socket) -> tuple[list[bytes], list[int], list[tuple]]:
        """The datagrams waiting and, once the socket is empty, those that came within
        `batch_ms` of the first (bounded by the drain policy), each with its receive time.

        The loop sleeps at most once per drain (the rest of the window) rather than waking for
        each datagram: a wake-up costs more than reading a few queued datagrams."""
        datagrams: list[bytes] = []
        t_host: list[int] = []
        sources: list[tuple] = []
        # The policy's tests (DrainPolicy.done, .wait_ns) inlined: this runs once per datagram.
        limit, flush_ns = self.policy.max_datagrams, int(self.policy.flush_ms * 1e6)
        batch_ns = int(min(self.policy.batch_ms, self.policy.flush_ms) * 1e6)
        now_ns = time.time_ns
        stamped = self.kernel_timestamps
        recv, recvmsg, unpack = sock.recvfrom, sock.recvmsg, _TIMESPEC.unpack
        t0 = now_ns()
        slept = False
        while len(datagrams) < limit:
            try:
                # Any UDP datagram fits in 64 KiB: oversize ones are seen whole.
                if stamped:
                    data, anc, _, addr = recvmsg(65536, _CMSG_SPACE)
                else:
                    data, addr = recv(65536)
                    anc = None
            except (BlockingIOError, InterruptedError):
                left = batch_ns - (now_ns() - t0)
                if slept or not datagrams or left <= 0:
                    break
                time.sleep(left / 1e9)
                slept = True
                continue
            except OSError as err:  # e.g. an ICMP error surfacing: never fatal
                log.debug("recv: %s", err)
                break
            t = now_ns()
            if anc:
                _, kind, raw = anc[0]
                if kind == SO_TIMESTAMPNS and len(raw) == _TIMESPEC.size:
                    sec, nsec = unpack(raw)
                    t = sec * 1_000_000_000 + nsec
            t_host.append(t)
            datagrams.append(data)
            sources.append(addr)
            if now_ns() - t0 >= flush_ns:
                break
        return datagrams, t_host, sources

    def process(self, datagrams: list[bytes], t_host: list[int], sources: list[tuple]) -> None:
        """One drain: parse, drop duplicates, publish one bundle of every stream, then status."""
        blocked: set[int] = set()
        if self.sources is not None:
            ok = self.sources.allowed
            blocked = {d for d, a in enumerate(sources) if not ok(a[0])}
        parsed = parse_datagrams(datagrams, t_host_ns=t_host, blocked=blocked)
        duplicates = self.trackers.apply(parsed, now_s=time.monotonic())
        self.stats.add(parsed, valid=parsed.accepted + duplicates)
        if parsed.rejected:
            self.rejects.add(parsed, sources=[f"{a[0]}:{a[1]}" for a in sources])
        out = bundle(parsed, max_batch=self.settings.max_batch)  # the drain in one message
        if len(out):
            self.put(self._data_key, out.finish())
        for r in parsed.status:
            msg = UnitStatus(
                site=self.site,
                unit=r.unit,
                t_host_ns=r.t_host_ns,
                t_us=r.t_us,
                seq=r.seq,
                fields=r.fields,
            )
            self.put(keys.unit_status(self.site, r.unit), msg.to_bytes())

    def report(self, now: float) -> None:
        """Publish the health message and the rejection log lines that are due."""
        for line in self.rejects.lines(now):
            log.warning(line)
        dropped = socket_drops(self.inode) - self._drops_base if self._drops_base >= 0 else -1
        if dropped > self._drops_logged:
            log.warning(
                "the host dropped %d datagrams: ingest cannot keep up (too much load, or too "
                "few cores for this clinic)", dropped - self._drops_logged,
            )  # fmt: skip
            self._drops_logged = dropped
        tr = self.trackers
        if tr.evicted > self._evicted_logged:
            log.warning(
                "forgot %d idle sensor(s) to make room in the sensor table (max_sensors %d)",
                tr.evicted - self._evicted_logged, tr.max_sensors,
            )  # fmt: skip
            self._evicted_logged = tr.evicted
        resyncs = tr.resyncs()
        if resyncs > self._resyncs_logged:
            log.warning(
                "%d seq jump(s) too large to be loss: counted as resyncs, not lost samples",
                resyncs - self._resyncs_logged,
            )
        self._resyncs_logged = resyncs
        health = self.stats.report(
            site=self.site,
            instance=self.settings.instance,
            t_ns=time.time_ns(),
            uptime_s=now - self.started,
            trackers=self.trackers,
            rx_dropped=dropped,
        )
        self.put(keys.health(self.site, "ingest", self.settings.instance), health.to_bytes())

    def close(self) -> None:
        for pub in self._pubs.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._pubs.clear()


def main(conf: zenoh.Config, settings: IngestSettings, *, stop: threading.Event) -> int:
    """Receive, parse, account and publish until `stop` is set."""
    sock, rcvbuf = open_socket(settings)
    host, port = sock.getsockname()
    if rcvbuf < settings.rcvbuf:
        log.warning(
            "SO_RCVBUF is %d bytes, not %d: raise net.core.rmem_max", rcvbuf, settings.rcvbuf
        )
    period = settings.health_period_s
    with contextlib.closing(sock), zenoh.open(conf) as session:
        ingest = Ingest(
            session,
            settings,
            inode=os.fstat(sock.fileno()).st_ino,
            kernel_timestamps=enable_timestamps(sock),
        )
        print(
            f"ingest: listening on udp {host}:{port} (SO_RCVBUF {rcvbuf} bytes), "
            f"site {settings.site}",
            flush=True,
        )
        next_health = ingest.started + period
        while not stop.is_set():
            wait = min(0.25, max(0.0, next_health - time.monotonic()))
            if select.select([sock], [], [], wait)[0]:
                batch = ingest.drain(sock)
                try:
                    ingest.process(*batch)
                except Exception:  # input must never stop the service
                    log.exception("error processing %d datagram(s); continuing", len(batch[0]))
            now = time.monotonic()
            if now >= next_health:
                next_health = max(next_health + period, now)
                try:
                    ingest.report(now)
                except Exception:  # a report must not stop the service either
                    log.exception("health report failed; continuing")
        ingest.report(time.monotonic())
        ingest.close()
    return 0
