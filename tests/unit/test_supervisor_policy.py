"""Restart back-off of `kinestream run`."""

from services.supervisor.policy import RestartPolicy


def test_backoff_doubles_then_resets_after_a_healthy_run() -> None:
    p = RestartPolicy(base_s=0.2, max_s=1.0, healthy_s=10.0, burst=100)
    delays = [p.next_delay(now=float(i), ran_for_s=0.5) for i in range(5)]
    assert delays == [0.2, 0.4, 0.8, 1.0, 1.0]
    assert p.next_delay(now=10.0, ran_for_s=30.0) == 0.2


def test_crash_loop_gives_up_within_the_window_and_recovers_after_it() -> None:
    p = RestartPolicy(burst=3, window_s=60.0)
    assert all(p.next_delay(now=t, ran_for_s=0.1) is not None for t in (0.0, 1.0, 2.0))
    assert p.next_delay(now=3.0, ran_for_s=0.1) is None
    assert p.next_delay(now=70.0, ran_for_s=0.1) is not None
