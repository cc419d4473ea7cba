"""Filter bank: sample period, reorder buffer, reboots, gaps, resync, batching, 6D/9D, and
convergence on simulated raw data against the simulator's truth."""

from __future__ import annotations

import numpy as np
import pytest
import vqf

from schemas.batches import FLAG_RESYNC, IMU
from schemas.quat import to_rotation
from services.fusion.filters import FilterBank
from services.fusion.imu_filter import ImuFilter, estimate_period
from services.fusion.reorder import ReorderBuffer

HOST0 = 1_700_000_000_000_000_000


def tumble(n: int, *, fs: float = 60.0, rate: float = 1.0, seed: int = 0) -> np.ndarray:
    """IMU samples of a sensor turning at `rate` rad/s about a tilted axis, gravity and field
    consistent with the motion (so the filter has nothing to correct)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs
    axis = np.array([0.3, 0.4, 0.866])
    axis /= np.linalg.norm(axis)
    r = Rotation.from_rotvec(np.outer(rate * t, axis))  # sensor -> ENU
    x = IMU.empty(n)
    x["t_us"] = 10_000_000 + np.rint(t * 1e6).astype(np.int64)
    x["t_host_ns"] = HOST0 + (t * 1e9).astype(np.int64)
    x["seq"] = (4_294_967_290 + np.arange(n)) % (1 << 32)  # wraps on purpose
    x["gyr"] = np.tile(axis * rate, (n, 1)) + 1e-4 * rng.standard_normal((n, 3))
    x["acc"] = r.inv().apply([0.0, 0.0, 9.81])
    x["mag"] = r.inv().apply([0.0, 25.0, -40.0])
    return x


def reference(x: np.ndarray, fs: float = 60.0) -> np.ndarray:
    return vqf.VQF(1 / fs).updateBatch(
        np.ascontiguousarray(x["gyr"]),
        np.ascontiguousarray(x["acc"]),
        np.ascontiguousarray(x["mag"]),
    )["quat9D"]


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees((to_rotation(a).inv() * to_rotation(b)).magnitude())


# --- sample period
def test_period_snaps_to_nominal_rates_and_measures_others() -> None:
    t = np.rint(np.arange(20) * 1e6 / 60.0 * (1 + 80e-6)).astype(np.int64)  # 60 Hz, 80 ppm
    assert estimate_period(t) == pytest.approx(1 / 60)
    assert estimate_period(np.rint(np.arange(20) * 1e6 / 31.0).astype(np.int64)) == 1 / 30
    broad = np.rint(np.arange(40) * 1e6 / 285.714).astype(np.int64)
    assert estimate_period(broad) == pytest.approx(1 / 285.714, rel=1e-5)
    lossy = np.delete(np.arange(20) * 8333, [3, 4, 9])  # 120 Hz with holes
    assert estimate_period(lossy) == 1 / 120
    assert estimate_period(np.array([0, 16667])) is None


# --- reorder buffer
def test_reorder_buffer_sorts_late_samples_in_and_drops_later_ones() -> None:
    x = tumble(30)
    rb = ReorderBuffer(window_us=50_000)
    order = [0, 1, 2, 4, 3, 5, 6, 7, 9, 8, *range(10, 20)]  # two swaps of neighbours
    released = []
    for i in order:
        released += [r.samples for r in rb.push(x[i : i + 1])]
    released += [r.samples for r in rb.flush()]
    got = np.concatenate(released)["t_us"]
    assert np.array_equal(got, x["t_us"][:20])
    assert rb.late_dropped == 0
    # Consecutive record counters continue the stream: released at once, nothing held.
    (r,) = rb.push(x[20:25])
    assert np.array_equal(r.samples["t_us"], x["t_us"][20:25]) and rb.pending == 0
    # A sample older than what went out already is dropped and counted.
    assert rb.push(x[2:3]) == []
    assert rb.late_dropped == 1
    # After a hole (26 missing) samples wait for the window, so 26 can still sort in ...
    assert rb.push(x[27:29]) == [] and rb.pending == 2
    rb.push(x[28:29])  # duplicate of a held sample
    assert rb.duplicates == 1
    # ... and when it comes, the run is consecutive again: all of it goes on at once.
    out = np.concatenate([r.samples for r in rb.push(x[25:27])])["t_us"]
    assert np.array_equal(out, x["t_us"][25:29]) and rb.pending == 0


def test_reorder_buffer_detects_reboots_by_time_and_by_seq() -> None:
    x = tumble(120)
    rb = ReorderBuffer(window_us=0)
    rb.period_us = 16_667
    rb.push(x[:60])
    after = x[60:90].copy()
    after["t_us"] = 20_000 + np.arange(30) * 16_667  # t_us restarted
    rel = rb.push(after)
    assert rel[0].reset and len(rel[-1].samples) == 30 and rb.reboots == 1
    # seq restarting while t_us goes on is a restart too.
    later = x[90:100].copy()
    later["t_us"] = after["t_us"][-1] + 16_667 * np.arange(1, 11)
    later["seq"] = np.arange(10)
    assert rb.push(later)[0].reset and rb.reboots == 2


# --- the VQF path
def test_batches_equal_one_update_batch_call() -> None:
    x = tumble(600)
    bank = FilterBank(reorder_window_s=0.05)
    outs = []
    for k in range(0, len(x), 7):
        outs += bank.push("u", 0, IMU, x[k : k + 7])
    outs += bank.flush("u", 0)
    q = np.concatenate([o.quat for o in outs])
    assert np.array_equal(np.concatenate([o.t_us for o in outs]), x["t_us"])
    assert np.array_equal(q, reference(x))  # bit for bit
    flags = np.concatenate([o.flags for o in outs])
    assert flags[0] & FLAG_RESYNC and not (flags[1:] & FLAG_RESYNC).any()


def test_lost_samples_are_filled_not_fed_as_one_long_step() -> None:
    x = tumble(400, rate=1.5)
    lossy = np.delete(x, [200, 201, 202])
    f = ImuFilter()
    o = f.feed(lossy)
    assert o is not None and f.filled == 3
    ref = reference(x)
    keep = np.delete(np.arange(len(x)), [200, 201, 202])
    err = angle_deg(o.quat, ref[keep])
    assert err.max() < 0.1  # interpolated steps: as if nothing was lost
    # Feeding the hole as one step would lose 3 steps of 1.5 rad/s / 60 Hz (4.3°).
    naive = vqf.VQF(1 / 60).updateBatch(
        np.ascontiguousarray(lossy["gyr"]),
        np.ascontiguousarray(lossy["acc"]),
        np.ascontiguousarray(lossy["mag"]),
    )["quat9D"]
    assert angle_deg(naive[200:210], ref[keep][200:210]).max() > 1.0


def test_a_batch_with_holes_feeds_vqf_the_interpolated_rows_bit_for_bit() -> None:
    """The irregular path against a reference written out: every row of a batch with a hole
    is prev + (1 - m / s) (cur - prev) for the step m before each real sample, s its steps
    (so s = 1 gives prev + (cur - prev)); the first batch's last sample is the first prev, a
    sample too close to the one before is dropped."""
    x = tumble(300, rate=1.5)
    lost = [100, 101, 150]  # a hole right after the first batch, and one inside
    second = np.delete(x[100:200], [i - 100 for i in lost])
    close = second[40:41].copy()
    close["t_us"] += 1000  # 1 ms after a sample of a 60 Hz stream: not a frame step
    second = np.concatenate([second[:41], close, second[41:]])
    f = ImuFilter()
    o1, o2 = f.feed(x[:100]), f.feed(second)
    assert o1 is not None and o2 is not None
    assert (f.filled, f.too_close) == (3, 1)
    keep = np.delete(np.arange(200), lost)
    assert np.array_equal(np.concatenate([o1.t_us, o2.t_us]), x["t_us"][keep])

    v = np.concatenate([x["acc"], x["gyr"], x["mag"]], axis=1)[:200]
    rows = [v[i] for i in range(100)]
    for k in keep[keep >= 100]:
        prev, s = v[keep[np.searchsorted(keep, k) - 1]], k - keep[np.searchsorted(keep, k) - 1]
        rows += [prev + (1.0 - m / s) * (v[k] - prev) for m in range(s - 1, -1, -1)]
    fed = np.array(rows)
    ref = vqf.VQF(1 / 60).updateBatch(
        np.ascontiguousarray(fed[:, 3:6]),
        np.ascontiguousarray(fed[:, 0:3]),
        np.ascontiguousarray(fed[:, 6:9]),
    )
    assert np.array_equal(np.concatenate([o1.quat, o2.quat]), ref["quat9D"][keep])
    assert np.array_equal(np.concatenate([o1.bias, o2.bias]), ref["bias"][keep])


def test_a_long_gap_resyncs_and_keeps_the_bias() -> None:
    x = tumble(900, rate=0.0)
    x["gyr"] += [0.01, -0.02, 0.005]  # a bias for VQF to learn at rest
    gap = x.copy()
    gap["t_us"][600:] += 2_000_000  # 2 s hole before sample 600
    f = ImuFilter(resync_gap_us=500_000)
    o1 = f.feed(gap[:600])
    bias_before = o1.bias[-1].copy()
    o2 = f.feed(gap[600:])
    assert f.resyncs == 1 and o2.flags[0] & FLAG_RESYNC and o2.resync_at == 0
    assert np.allclose(o2.bias[0], bias_before, atol=1e-3)
    assert np.linalg.norm(bias_before) > 0.005  # it did learn something to keep


def test_6d_mode_ignores_the_magnetometer() -> None:
    x = tumble(300)
    y = x.copy()
    y["mag"] = [[40.0, -3.0, 7.0]] * len(y)  # nonsense field
    a = FilterBank(mode9d=False, reorder_window_s=0).push("u", 0, IMU, x)[0].quat
    b = FilterBank(mode9d=False, reorder_window_s=0).push("u", 0, IMU, y)[0].quat
    assert np.array_equal(a, b)
    c = FilterBank(mode9d=True, reorder_window_s=0).push("u", 0, IMU, y)[0].quat
    assert angle_deg(a, c)[-1] > 1.0


def test_reboot_resets_the_filter() -> None:
    x = tumble(300)
    bank = FilterBank(reorder_window_s=0)
    bank.push("u", 0, IMU, x[:200])
    after = x[200:].copy()
    after["t_us"] = 5_000 + np.arange(100) * 16_667
    outs = bank.push("u", 0, IMU, after)
    assert bank.counters()["resets"] == 1
    assert outs and outs[0].flags[0] & FLAG_RESYNC


# --- convergence on the simulator's raw data
def test_fusion_of_simulated_raw_data_converges_to_the_truth() -> None:
    from services.simulator.core import simulate_session

    sim = simulate_session(seed=11, duration_s=40.0)
    bank = FilterBank()
    for s in (0, 1):
        x = IMU.empty(sim.n)
        x["t_us"] = sim.t_us
        x["t_host_ns"] = HOST0 + (sim.t_s * 1e9).astype(np.int64)
        x["seq"] = np.arange(sim.n)
        x["acc"], x["gyr"], x["mag"] = sim.acc[s], sim.gyr[s], sim.mag[s]
        outs = []
        for k in range(0, sim.n, 6):
            outs += bank.push("sim", s, IMU, x[k : k + 6])
        outs += bank.flush("sim", s)
        q = np.concatenate([o.quat for o in outs])
        t = np.concatenate([o.t_us for o in outs])
        idx = np.searchsorted(sim.t_us, t)
        err = angle_deg(q, sim.sensor_quat[s, idx])
        settled = sim.t_s[idx] > 10.0
        still = settled & (sim.phase[idx] == "static")
        # After settling: below 1° (median over the movement; the forearm's centripetal
        # acceleration costs a little inclination at the fastest strokes) and at rest.
        assert np.median(err[settled]) < 1.0, s
        assert err[settled].max() < 3.0, s
        if still.any():
            assert err[still].max() < 1.0, s
        assert err[:30].max() > err[settled].min()  # it did converge from somewhere
