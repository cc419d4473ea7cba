"""A service's loop waits for input in `runtime.service.Inbox`; the stop signal must end it at
once. In CPython 3.11 a signal handled while `SimpleQueue.get(timeout=...)` waits, once the
timeout has passed, made the next wait endless: services stopped by SIGINT went on waiting for
input that no longer came until their watchdog ended them (the recorder's files then torn).
Each probe is a loop like the services' (a 5 ms wait, another thread busy as Zenoh's are),
stopped by SIGINT."""

from __future__ import annotations

import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path

from runtime.service import Inbox

ROOT = Path(__file__).resolve().parents[2]
PROBE = """
import threading
from runtime.cli import stop_on_signals
from runtime.service import Inbox

stop = stop_on_signals(grace_s=3.0)
def busy():  # a thread that wants the interpreter, as Zenoh's callbacks do
    while True:
        sum(range(1000))
threading.Thread(target=busy, daemon=True).start()
inbox = Inbox(100)
print("ready", flush=True)
while not stop.is_set():
    inbox.take(10, timeout_s=0.005)
print("stopped", flush=True)
"""


def test_the_stop_signal_ends_a_loop_waiting_in_the_inbox() -> None:
    results = []
    for _ in range(12):  # (one run in three hung with SimpleQueue.get's timed wait)
        p = subprocess.Popen(
            [sys.executable, "-c", PROBE], cwd=ROOT, stdout=subprocess.PIPE, text=True
        )
        assert p.stdout is not None and p.stdout.readline() == "ready\n"
        p.send_signal(signal.SIGINT)
        try:
            out, _ = p.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            out, _ = p.communicate()
        results.append((p.returncode, out.strip()))
    # The watchdog (3 s) ends a hung probe with 1 and no "stopped".
    assert results == [(0, "stopped")] * 12


def test_a_waiting_take_gets_what_another_thread_puts_and_times_out_empty() -> None:
    inbox = Inbox(10)
    assert inbox.take(5, timeout_s=0.01) == []  # nothing came
    with_item = threading.Timer(0.05, inbox.put, args=(("t", "k", b"x", 1),))
    with_item.start()
    assert inbox.take(5, timeout_s=5.0) == [("t", "k", b"x", 1)]  # woken by the put
    with_item.join()
    cb = inbox.callback("seg")

    class Sample:
        key_expr = "a/b"

        class payload:  # (Zenoh's attribute name)
            @staticmethod
            def to_bytes() -> bytes:
                return b"p"

    threading.Timer(0.05, cb, args=(Sample,)).start()
    (item,) = inbox.take(5, timeout_s=5.0)  # woken by a Zenoh callback's put
    assert item[:3] == ("seg", "a/b", b"p")
    try:
        inbox.get(timeout=0)
        raise AssertionError("an empty inbox gave an item")
    except queue.Empty:
        pass
