"""The UDP edge: send prepared datagrams on schedule (real time, scaled, or paced flat out)."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Sequence
from contextlib import suppress

import numpy as np

# Flat out would overflow a 4 MiB receive buffer on loopback within milliseconds; 20k
# datagrams/s is well above ingest's target yet lets a single reader keep up.
MAX_RATE_DPS = 20_000.0
_CHECK_EVERY = 64


def open_sender_socket(*, broadcast: bool = False) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if broadcast:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    return sock


def send_datagrams(
    sock: socket.socket,
    addr: tuple[str, int],
    payloads: Sequence[bytes],
    send_t: np.ndarray,
    *,
    speed: float | None = 1.0,
    max_rate: float = MAX_RATE_DPS,
    stop: threading.Event | None = None,
) -> int:
    """Send `payloads` in order; returns how many were sent (fewer if stopped or interrupted).

    `send_t` (M,) s after the start at which each is due, at `speed` times real time (1.0 =
    real time); `speed=None` sends as fast as `max_rate` datagrams/s allows.
    """
    t0 = time.monotonic()
    sent = 0
    try:
        for i, payload in enumerate(payloads):
            if stop is not None and stop.is_set():
                break
            if speed is not None:
                delay = t0 + send_t[i] / speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            elif i % _CHECK_EVERY == 0:
                delay = t0 + i / max_rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            # No receiver (ICMP port unreachable) or a full buffer: UDP loses it silently.
            with suppress(OSError):
                sock.sendto(payload, addr)
            sent += 1
    except KeyboardInterrupt:
        pass
    return sent
