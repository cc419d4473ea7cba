"""The ingest's UDP socket: binding, kernel receive times, draining a burst of datagrams."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import logging
import os
import socket
import struct
import sys
import time

import numpy as np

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
# A receive buffer beyond net.core.rmem_max, for a process with CAP_NET_ADMIN (Python does not
# name SO_RCVBUFFORCE either).
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33 if sys.platform == "linux" else None)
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
    if (
        SO_RCVBUFFORCE is not None
        and sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) < settings.rcvbuf
    ):
        with contextlib.suppress(OSError):  # beyond rmem_max: needs CAP_NET_ADMIN
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, settings.rcvbuf)
    try:
        sock.bind((settings.host, settings.port))
    except OSError as err:
        sock.close()
        raise IngestError(f"cannot bind udp {settings.host}:{settings.port}: {err}") from None
    sock.setblocking(False)
    return sock, sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


# --- recvmmsg: many datagrams per system call (Linux) ---------------------------------------
# Python's socket has no recvmmsg; one recvmsg per datagram costs a system call and ~2 µs of
# interpreter work (ancillary tuples, the address tuple, a 64 KiB buffer) per datagram. Through
# ctypes, one call fills up to `slots` preallocated buffers; lengths and kernel times are read
# for all of them at once with numpy.
class Iovec(ctypes.Structure):
    _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]


class Msghdr(ctypes.Structure):
    _fields_ = [
        ("name", ctypes.c_void_p),
        ("namelen", ctypes.c_uint32),
        ("iov", ctypes.c_void_p),
        ("iovlen", ctypes.c_size_t),
        ("control", ctypes.c_void_p),
        ("controllen", ctypes.c_size_t),
        ("flags", ctypes.c_int),
    ]


class Mmsghdr(ctypes.Structure):
    _fields_ = [("hdr", Msghdr), ("len", ctypes.c_uint)]


class _SockaddrIn(ctypes.Structure):
    _fields_ = [
        ("family", ctypes.c_ushort),
        ("port", ctypes.c_ubyte * 2),  # network order
        ("addr", ctypes.c_ubyte * 4),
        ("zero", ctypes.c_ubyte * 8),
    ]


def _libc_recvmmsg():
    if sys.platform != "linux":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        f = libc.recvmmsg
    except (OSError, AttributeError):
        return None
    f.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_void_p]
    f.restype = ctypes.c_int
    return f


_RECVMMSG = _libc_recvmmsg()
MSG_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0x40)
SLOT_BYTES = 65536  # any UDP datagram fits: oversize ones are seen whole, as with recvfrom
# (64 slots: 4 MiB of buffers, allocated once per socket)


class MultiReceiver:
    """Preallocated buffers for `slots` datagrams per recvmmsg call on one AF_INET socket."""

    def __init__(self, sock: socket.socket, *, slots: int = 64) -> None:
        if _RECVMMSG is None or sock.family != socket.AF_INET:
            raise IngestError("recvmmsg needs Linux and an AF_INET socket")
        self.fd, self.slots = sock.fileno(), slots
        self._data = ctypes.create_string_buffer(slots * SLOT_BYTES)
        self._view = memoryview(self._data).cast("B")
        self._names = (_SockaddrIn * slots)()
        cspace = _CMSG_SPACE or 32
        self._cspace = cspace
        self._control = ctypes.create_string_buffer(slots * cspace)
        self._iov = (Iovec * slots)()
        self._msgs = (Mmsghdr * slots)()
        base = ctypes.addressof(self._data)
        for i in range(slots):
            self._iov[i].base, self._iov[i].len = base + i * SLOT_BYTES, SLOT_BYTES
        for i in range(slots):
            h = self._msgs[i].hdr
            h.name = ctypes.addressof(self._names[i])
            h.namelen = ctypes.sizeof(_SockaddrIn)
            h.iov, h.iovlen = ctypes.addressof(self._iov[i]), 1
            h.control = ctypes.addressof(self._control) + i * cspace
            h.controllen = cspace
        self._reset = bytes(self._msgs)  # each call gets fresh headers (the kernel writes them)
        self._dirty = 0
        self._msgs_at = ctypes.addressof(self._msgs)
        stride = ctypes.sizeof(Mmsghdr)
        self._len = np.frombuffer(self._msgs, dtype=np.uint32)[_LEN_OFF // 4 :: stride // 4]
        self._ctl_len = np.frombuffer(self._msgs, dtype=np.uint64)[_CTL_LEN_OFF // 8 :: stride // 8]
        self._ctl = np.frombuffer(self._control, dtype=np.uint8).reshape(slots, cspace)
        self._addr = np.frombuffer(self._names, dtype=np.uint8).reshape(slots, -1)
        self._sources: dict[int, tuple[str, int]] = {}
        self._level_type = np.array([socket.SOL_SOCKET, SO_TIMESTAMPNS or 0], dtype=np.int32)

    def receive(self, n: int) -> tuple[list[bytes], list[int] | None, list[tuple]] | None:
        """Up to `n` (<= slots) waiting datagrams, their kernel receive times (None if not
        stamped) and senders; None if none is waiting (EAGAIN)."""
        if self._dirty:  # the headers the last call filled: fresh lengths for the kernel
            ctypes.memmove(self._msgs, self._reset, self._dirty * ctypes.sizeof(Mmsghdr))
        got = _RECVMMSG(self.fd, self._msgs_at, min(n, self.slots), MSG_DONTWAIT, None)
        self._dirty = max(got, 0)
        if got < 0:
            err = ctypes.get_errno()
            if err in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
                return None
            raise OSError(err, os.strerror(err))
        if got < _FEW:
            return self._few(got)
        lens = self._len[:got].tolist()
        view = self._view
        data = [bytes(view[i * SLOT_BYTES : i * SLOT_BYTES + k]) for i, k in enumerate(lens)]
        ctl = self._ctl[:got]
        t_host = None
        lt = ctl[:, 8:16].view(np.int32)  # cmsg_level, cmsg_type after the size_t cmsg_len
        stamped = (self._ctl_len[:got] >= _CMSG_TS_LEN).all()
        if stamped and (lt == self._level_type).all():
            ts = ctl[:, 16:32].view(np.int64)  # the timespec: seconds, nanoseconds
            t_host = (ts[:, 0] * 1_000_000_000 + ts[:, 1]).tolist()
        a = self._addr[:got]
        ip = a[:, 4:8].view(np.uint32)[:, 0].astype(np.int64)
        keys = (ip << 16) | a[:, 2:4].view(">u2")[:, 0].astype(np.int64)
        sources, cache = [], self._sources
        for k in keys.tolist():
            src = cache.get(k)
            if src is None:
                src = self._source(k, struct.pack("<I", k >> 16), k & 0xFFFF)
            sources.append(src)
        return data, t_host, sources

    def _source(self, key: int, ip4: bytes, port: int) -> tuple[str, int]:
        if len(self._sources) > 4096:  # bounded: senders come from the network
            self._sources.clear()
        src = self._sources[key] = (socket.inet_ntoa(ip4), port)
        return src

    def _few(self, got: int) -> tuple[list[bytes], list[int] | None, list[tuple]]:
        """`receive`'s result for a few datagrams: struct per message (numpy's fixed cost
        per call is more than that at a low rate)."""
        msgs, ctl, names, view = self._msgs, self._control, self._names, self._view
        stride, cspace = ctypes.sizeof(Mmsghdr), self._cspace
        data, t_host, sources = [], [], []
        stamped = SO_TIMESTAMPNS is not None
        for i in range(got):
            (k,) = _U32.unpack_from(msgs, i * stride + _LEN_OFF)
            data.append(bytes(view[i * SLOT_BYTES : i * SLOT_BYTES + k]))
            (clen,) = _U64.unpack_from(msgs, i * stride + _CTL_LEN_OFF)
            _, level, kind, sec, nsec = _CMSG_TS.unpack_from(ctl, i * cspace)
            if clen >= _CMSG_TS_LEN and level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                t_host.append(sec * 1_000_000_000 + nsec)
            else:
                stamped = False
            port, ip4 = _SIN.unpack_from(names, i * ctypes.sizeof(_SockaddrIn))
            key = (int.from_bytes(ip4, "little") << 16) | port
            src = self._sources.get(key)
            sources.append(src if src is not None else self._source(key, ip4, port))
        return data, t_host if stamped else None, sources


_FEW = 16  # fewer datagrams in one call: `_few`
_U32, _U64 = struct.Struct("=I"), struct.Struct("=Q")
_LEN_OFF = Mmsghdr.len.offset
_CTL_LEN_OFF = Mmsghdr.hdr.offset + Msghdr.controllen.offset
_CMSG_TS = struct.Struct("=Qiiqq")  # cmsghdr (len, level, type), then the timespec
_CMSG_TS_LEN = _CMSG_TS.size  # CMSG_LEN(timespec) on 64-bit Linux: 32
_SIN = struct.Struct("!2xH4s")  # sockaddr_in: family, port, address (network order)


def drain_many(rx: MultiReceiver, policy: DrainPolicy, *, sensors: int = 0) -> Drained:
    """`drain` with recvmmsg: the same policy, up to `rx.slots` datagrams per call."""
    datagrams: list[bytes] = []
    t_host: list[int] = []
    sources: list[tuple] = []
    limit, flush_ns = policy.max_datagrams, int(policy.flush_ms * 1e6)
    batch_ns = policy.window_ns(sensors=sensors)
    now_ns = time.time_ns
    t0 = now_ns()
    slept = False
    while len(datagrams) < limit:
        try:
            got = rx.receive(limit - len(datagrams))
        except OSError as err:  # e.g. an ICMP error surfacing: never fatal
            log.debug("recvmmsg: %s", err)
            break
        if got is None:
            left = batch_ns - (now_ns() - t0)
            if slept or not datagrams or left <= 0:
                break
            time.sleep(left / 1e9)
            slept = True
            continue
        data, times, addrs = got
        datagrams += data
        t_host += times if times is not None else [now_ns()] * len(data)
        sources += addrs
        if now_ns() - t0 >= flush_ns:
            break
    return datagrams, t_host, sources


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
        self.multi: MultiReceiver | None = None
        if _RECVMMSG is not None and self.stamped:
            self.multi = MultiReceiver(self.sock)

    def fileno(self) -> int:
        return self.sock.fileno()

    def drain(self, *, sensors: int = 0) -> Drained:
        """One drain; `sensors`: how many the site streams (sizes the batching window)."""
        if self.multi is not None:
            return drain_many(self.multi, self.policy, sensors=sensors)
        return drain(self.sock, self.policy, sensors=sensors, stamped=self.stamped)

    def dropped(self) -> int:
        """Datagrams the host dropped unread since the socket opened (-1: unknown)."""
        if self._drops_base < 0:
            return -1
        return socket_drops(self.inode) - self._drops_base

    def close(self) -> None:
        self.sock.close()
