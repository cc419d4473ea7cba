"""A sensor's calibration ring: per pass the pass's output of all sensors and the sensor's index
in it (`beds.PassOutput`, `beds.Ring`), read back as that sensor's rows only."""

from __future__ import annotations

import numpy as np

from services.fusion.assignment import Slot
from services.fusion.beds import PassOutput, Ring

SLOT = Slot("u0", 1, "bed-1", "p", "thigh", (0.0, 0.0, 0.0), np.array([1.0, 0.0, 0.0, 0.0]))


def pass_output(t0_ns: int, sizes: list[int], gyr_z: float = 0.0) -> PassOutput:
    """A pass of len(sizes) sensors, sensor k with sizes[k] samples 10 ms apart from t0_ns;
    quat row i is (i, k, 0, 0) with k its sensor, bias 0, raw readings in a block whose
    sensor k starts at row 100 + 10 k."""
    ends = np.cumsum(sizes)
    starts = ends - sizes
    n = int(ends[-1])
    t_ns = np.concatenate([t0_ns + 10_000_000 * np.arange(s) for s in sizes]).astype(np.int64)
    quat = np.zeros((n, 4))
    quat[:, 0] = np.arange(n)
    quat[:, 1] = np.repeat(np.arange(len(sizes)), sizes)
    raw_n = 100 + 10 * len(sizes) + max(sizes)
    acc = np.tile([0.0, 0.0, 9.81], (raw_n, 1))
    gyr = np.zeros((raw_n, 3))
    gyr[:, 2] = gyr_z
    mag = np.arange(raw_n * 3, dtype=np.float64).reshape(-1, 3)
    return PassOutput(
        t_ns,
        quat,
        np.zeros((n, 3)),
        starts.tolist(),
        ends.tolist(),
        t_ns[ends - 1].tolist(),
        [(acc, gyr, mag)] * len(sizes),
        [100 + 10 * k for k in range(len(sizes))],
    )


def test_a_window_takes_the_sensors_own_rows_of_each_pass() -> None:
    ring = Ring()
    p1, p2 = pass_output(0, [3, 2, 4]), pass_output(40_000_000, [2, 4])
    ring.add(p1, 2, p1.last[2])
    ring.add(p2, 1, p2.last[1])
    assert ring.latest_ns == 70_000_000
    w = ring.window(SLOT, 10_000_000, 60_000_000, 0.01)
    # Sensor 2 of the first pass (rows 5..8, t 0..30 ms), sensor 1 of the second (rows 2..5,
    # t 40..70 ms), cut to 10..60 ms.
    assert w.t_ns.tolist() == [
        10_000_000,
        20_000_000,
        30_000_000,
        40_000_000,
        50_000_000,
        60_000_000,
    ]
    assert (
        w.quat[:, 0].tolist() == [6, 7, 8, 2, 3, 4] and w.quat[:, 1].tolist() == [2] * 3 + [1] * 3
    )
    # Raw readings from the sensor's own row on in the block: 120 + i (first), 110 + i (second).
    assert (w.mag[:, 0] / 3).tolist() == [121, 122, 123, 110, 111, 112]
    assert [len(t) for t in ring.times()] == [4, 4]


def test_trim_drops_whole_passes_by_the_sensors_newest_time_and_a_clock_restart_clears() -> None:
    ring = Ring()
    outs = [pass_output(40_000_000 * i, [2, 4]) for i in range(3)]
    for o in outs:
        ring.add(o, 0, o.last[0])  # sensor 0: newest at 10, 50, 90 ms
    ring.trim(50_000_000)
    assert list(ring.outputs) == outs[1:] and list(ring.rows) == [0, 0]
    back = pass_output(0, [1, 1])  # session time 1 s behind the newest: a new epoch
    ring.latest_ns = 1_500_000_000
    ring.add(back, 1, back.last[1])
    assert list(ring.outputs) == [back] and list(ring.rows) == [1] and ring.latest_ns == 0


def test_moved_checks_the_sensors_own_gyro_and_caches_it_per_pass() -> None:
    ring = Ring()
    still, turning = pass_output(0, [4, 4]), pass_output(40_000_000, [4, 4], gyr_z=0.5)
    ring.add(still, 1, still.last[1])
    ring.add(turning, 0, turning.last[0])
    assert not ring.moved(0, 35_000_000, 0.1)  # only the still pass lies wholly inside
    assert ring.moved(0, 80_000_000, 0.1)
    assert still.gyr_max == [None, 0.0] and turning.gyr_max == [0.5, None]
