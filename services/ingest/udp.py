"""The ingest's UDP socket: binding, kernel receive times, draining a burst of datagrams."""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import struct
import sys
import time

from services.ingest.batcher import DrainPolicy
from services.ingest.health import socket_drops
from services.ingest.protocol import IngestError
from services.ingest.settings import IngestSettings

log = logging.getLogger("kinestream.ingest")

# Kernel receive timestamps (Linux SO_TIMESTAMPNS, also its SCM type; Python does not name
# it): a datagram's t_host_ns is when it reached the host, not when the loop read it, so the
# batching window and scheduling delays do not blur the host clock fusion aligns units to.
SO_TIMESTAMPNS = 35 if sys.platform == "linux" else None
_TIMESPEC = struct.Struct("qq")
_CMSG_SPACE = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0

Drained = tuple[list[bytes], list[int], list[tuple]]  # datagrams, receive ns, senders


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


def drain(
    sock: socket.socket, policy: DrainPolicy, *, sensors: int = 0, stamped: bool = False
) -> Drained:
    """The datagrams waiting and, once the socket is empty, those that came within the
    policy's window of the first (for `sensors` streaming; bounded by the drain policy), each
    with its receive time (the kernel's if `stamped`, see `enable_timestamps`) and sender.

    The loop sleeps at most once per drain (the rest of the window) rather than waking for
    each datagram: a wake-up costs more than reading a few queued datagrams."""
    datagrams: list[bytes] = []
    t_host: list[int] = []
    sources: list[tuple] = []
    # The policy's tests (DrainPolicy.done, .wait_ns) inlined: this runs once per datagram.
    limit, flush_ns = policy.max_datagrams, int(policy.flush_ms * 1e6)
    batch_ns = policy.window_ns(sensors=sensors)
    now_ns = time.time_ns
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


class UdpSource:
    """The bound socket, its drain policy and the kernel's count of datagrams it dropped."""

    def __init__(self, settings: IngestSettings) -> None:
        self.sock, self.rcvbuf = open_socket(settings)
        self.stamped = enable_timestamps(self.sock)
        self.policy = DrainPolicy(
            flush_ms=settings.flush_ms,
            batch_ms=settings.batch_ms,
            batch_per_sensor_ms=settings.batch_per_sensor_ms,
            max_datagrams=settings.max_drain,
        )
        self.inode = os.fstat(self.sock.fileno()).st_ino
        self._drops_base = socket_drops(self.inode)

    def fileno(self) -> int:
        return self.sock.fileno()

    def drain(self, *, sensors: int = 0) -> Drained:
        """One drain; `sensors`: how many the site streams (sizes the batching window)."""
        return drain(self.sock, self.policy, sensors=sensors, stamped=self.stamped)

    def dropped(self) -> int:
        """Datagrams the host dropped unread since the socket opened (-1: unknown)."""
        if self._drops_base < 0:
            return -1
        return socket_drops(self.inode) - self._drops_base

    def close(self) -> None:
        self.sock.close()
