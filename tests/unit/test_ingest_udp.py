"""The recvmmsg drain (many datagrams per system call) gives what the one-datagram-per-call
drain gives: the same datagrams whole and in order, their senders, kernel receive times."""

from __future__ import annotations

import os
import select
import socket
import sys
import time
from pathlib import Path

import pytest

from services.ingest.batcher import DrainPolicy
from services.ingest.settings import IngestSettings
from services.ingest.udp import (
    _RECVMMSG,
    MultiReceiver,
    UdpSource,
    drain,
    drain_many,
    enable_timestamps,
    open_socket,
)

pytestmark = pytest.mark.skipif(
    sys.platform != "linux" or _RECVMMSG is None, reason="recvmmsg is Linux's"
)
RECORD = "IMC1,imocap-{k:04d},{s},{k},{t},R,0.1,-0.2,0.98,1.5,-2.5,0.25,21.5,-4.75,-38.125"


def traffic(n: int) -> list[bytes]:
    """Datagrams of 1 to 3 records, one far over 1472 bytes (seen whole) every 17th."""
    out = []
    for k in range(n):
        recs = [RECORD.format(k=k, s=s, t=k * 8333) for s in range(1 + k % 3)]
        if k % 17 == 5:
            recs = recs * 200  # 15-45 kB
        out.append("\n".join(recs).encode())
    return out


def wait_readable(sock: socket.socket) -> None:
    deadline = time.monotonic() + 5
    while not select.select([sock], [], [], 0.05)[0]:
        assert time.monotonic() < deadline


def send_all(sock: socket.socket, txs: list[socket.socket], dgrams: list[bytes]) -> None:
    for i, d in enumerate(dgrams):
        txs[i % len(txs)].sendto(d, sock.getsockname())
    wait_readable(sock)


def test_recvmmsg_drain_equals_the_single_drain() -> None:
    settings = IngestSettings(host="127.0.0.1", port=0, batch_ms=1.0, rcvbuf=8 << 20)
    sock, _ = open_socket(settings)
    txs = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    try:
        for tx in txs:
            tx.bind(("127.0.0.1", 0))
        ports = [tx.getsockname()[1] for tx in txs]
        assert enable_timestamps(sock)
        policy = DrainPolicy(flush_ms=1000.0, batch_ms=1.0, max_datagrams=10_000)
        rx = MultiReceiver(sock, slots=16)  # fewer slots than datagrams: several calls
        sent = traffic(150)
        got = {}
        for name in ("single", "multi"):
            t_send = time.time_ns()
            send_all(sock, txs, sent)
            t_read = time.time_ns()
            if name == "single":
                got[name] = drain(sock, policy, stamped=True)
            else:
                got[name] = drain_many(rx, policy)
            data, t_host, sources = got[name]
            assert data == sent, name  # whole (the 15-45 kB ones too) and in order
            assert sources == [("127.0.0.1", ports[i % 2]) for i in range(len(sent))]
            # Kernel stamps: when each datagram reached the host. Those reassembled from IP
            # fragments (the 15-45 kB ones) need not follow the queue's order (seen: 1 ms).
            assert t_send <= min(t_host) and max(t_host) <= t_read + 10**9
        assert got["single"][0] == got["multi"][0] and got["single"][2] == got["multi"][2]
    finally:
        sock.close()
        for tx in txs:
            tx.close()


def test_recvmmsg_drain_keeps_the_policy_limit() -> None:
    settings = IngestSettings(host="127.0.0.1", port=0, batch_ms=0.0, rcvbuf=8 << 20)
    src = UdpSource(settings)
    try:
        assert src.multi is not None  # the service's source uses it on Linux
        src.policy = DrainPolicy(flush_ms=1000.0, batch_ms=0.0, max_datagrams=40)
        sent = traffic(100)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            send_all(src.sock, [tx], sent)
            parts = []
            while sum(map(len, parts)) < len(sent):
                data, t_host, sources = src.drain()
                assert len(data) == len(t_host) == len(sources) <= 40
                parts.append(data)
                if sum(map(len, parts)) < len(sent) and len(data) < 40:
                    wait_readable(src.sock)
        assert [len(p) for p in parts[:2]] == [40, 40]
        assert [d for p in parts for d in p] == sent
    finally:
        src.close()


def test_a_few_datagrams_per_call_read_the_same() -> None:
    """Below 16 datagrams a call is read with struct instead of numpy: the same result."""
    settings = IngestSettings(host="127.0.0.1", port=0, batch_ms=0.0, rcvbuf=8 << 20)
    sock, _ = open_socket(settings)
    try:
        assert enable_timestamps(sock)
        rx = MultiReceiver(sock)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.bind(("127.0.0.1", 0))
            for n in (1, 5, 15, 16, 17):
                sent = traffic(n)
                t_send = time.time_ns()
                send_all(sock, [tx], sent)
                got = rx.receive(64)
                assert got is not None
                data, t_host, sources = got
                assert data == sent and sources == [tx.getsockname()] * n, n
                assert t_host is not None and t_send <= t_host[0] <= t_host[-1] <= time.time_ns()
                assert t_host == sorted(t_host)
            assert rx.receive(64) is None  # nothing waiting
    finally:
        sock.close()


@pytest.mark.skipif(sys.platform != "linux", reason="Linux socket options")
def test_the_receive_buffer_goes_beyond_rmem_max_when_the_process_may() -> None:
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    request = 2 * rmem_max + (1 << 20)  # more than the cap allows anyone
    settings = IngestSettings(site="t", host="127.0.0.1", port=0, rcvbuf=request)
    sock, rcvbuf = open_socket(settings)
    sock.close()
    if os.geteuid() == 0:  # CAP_NET_ADMIN: SO_RCVBUFFORCE (Linux reports twice the size)
        assert rcvbuf == 2 * request
    else:
        assert rcvbuf == 2 * rmem_max
