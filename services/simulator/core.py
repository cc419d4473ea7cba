"""Pure simulator API: one Imocap-GIS unit (two MPU-9250s) on an arm doing the Table 4 protocol.

`simulate_session(...)` returns a `SimSession` with the truth (joint angles, segment and
sensor orientations, mounts, phases, repetitions) and the measured signals (accelerometer,
gyroscope, magnetometer) on the unit's own clock. No sockets here: other services import this
module in their tests. The wire format and impairments are re-exported from sibling modules.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.joints import JOINTS
from schemas.quat import from_rotation
from services.simulator.body import SECOND_MOTION, ArmModel, body_frame_facing
from services.simulator.impair import ImpairPlan, plan_impairments
from services.simulator.imu import EARTH_FIELD_UT, G, synthesize
from services.simulator.protocol_joints import build_joint_protocol
from services.simulator.protocol_table4 import EXERCISES, PHASES, Protocol, build_protocol, min_jerk
from services.simulator.wire import format_frames, format_status

__all__ = [
    "EARTH_FIELD_UT",
    "EXERCISES",
    "MOUNT_NOMINAL_DEG",
    "PHASES",
    "G",
    "ImpairPlan",
    "SimSession",
    "format_frames",
    "format_status",
    "plan_impairments",
    "simulate_session",
]

# Nominal mounts (what the clinic config says), intrinsic X-Y'-Z'' degrees: sensor 0 on the
# upper arm, sensor 1 on the forearm, as in the example clinic configuration.
MOUNT_NOMINAL_DEG = np.array([[0.0, 0.0, 90.0], [180.0, 0.0, 90.0]])
DISTURBANCE_UT = 20.0  # magnitude of the optional local magnetic disturbance


@dataclass
class SimSession:
    """One simulated unit session (N frames at `rate_hz` on the unit clock).

    Shapes: `t_s` (N,) true seconds since session start; `t_us` (N,) int64 unit clock µs;
    `segment_quat[seg]` (N, 4) wxyz segment -> ENU; `sensor_quat` (2, N, 4) wxyz sensor -> ENU
    (truth, noiseless); `acc` (2, N, 3) m/s², `gyr` (2, N, 3) rad/s, `mag` (2, N, 3) µT in the
    sensor frames (noisy; the gyroscope biased); `mount_nominal_deg` (2, 3); `mount_true` (2, 4)
    wxyz R_AS; `angles[col]` (N,) degrees; `phase` (N,) labels; `reps` (exercise, t0_s, t1_s).
    """

    arm: str
    rate_hz: float
    t_s: np.ndarray
    t_us: np.ndarray
    segments: tuple[str, str]
    segment_quat: dict[str, np.ndarray]
    sensor_quat: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    mag: np.ndarray
    mount_nominal_deg: np.ndarray
    mount_true: np.ndarray
    angles: dict[str, np.ndarray]
    phase: np.ndarray
    reps: list[tuple[str, float, float]]
    # Extra truth, for tests and the Motive writer.
    gyro_bias: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))  # (2, 3) rad/s
    heading_deg: float = 0.0  # facing direction, counter-clockwise from east
    clock_offset_us: int = 0  # unit clock at true session start
    clock_drift_ppm: float = 0.0  # unit clock runs fast by this much
    mag_disturbed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (N,)
    sensor_pos: np.ndarray = field(default_factory=lambda: np.zeros((2, 0, 3)))  # (2, N, 3) m
    model: ArmModel | None = field(default=None, repr=False)  # evaluates the pose at any time

    @property
    def n(self) -> int:
        return len(self.t_s)

    def unit_time_to_true(self, t_us: np.ndarray) -> np.ndarray:
        """Unit clock µs -> true session seconds (inverse of the simulated clock)."""
        dt = (np.asarray(t_us, dtype=np.int64) - self.clock_offset_us) * 1e-6
        return dt / (1.0 + self.clock_drift_ppm * 1e-6)


def _random_unit(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    v = rng.standard_normal((3,) if n is None else (n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _disturbance(protocol: Protocol, t_s: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """(N, 3) µT ENU: a local field (e.g. a metal bed frame) during part of flexion_max."""
    starts = [r[1] for r in protocol.reps if r[0] == "flexion_max"]
    a = (starts[0] if starts else protocol.duration_s / 2) + 1.0
    b, ramp = a + 8.0, 1.5
    env = min_jerk((t_s - a) / ramp) * min_jerk((b - t_s) / ramp)
    return env[:, None] * DISTURBANCE_UT * direction


def simulate_session(
    *,
    arm: str = "right",
    rate_hz: float = 60.0,
    seed: int = 0,
    misalign_deg: float = 3.0,
    gyro_bias_dps: float = 0.5,
    noise: float = 1.0,
    mag_disturbance: bool = False,
    static_s: float = 5.0,
    duration_s: float | None = None,
    clock_offset_us: int | None = None,
    clock_drift_ppm: float | None = None,
    end_static_s: float = 3.0,
    sway_deg: float = 1.5,
    heading_deg: float | None = None,
    joint: str = "elbow",
    movements: str = "all",
) -> SimSession:
    """Simulate one unit on `arm` ("right"/"left") doing the Table 4 protocol.

    `rate_hz` unit sample rate (30/60/120); `seed` makes everything reproducible (the
    trajectory does not depend on `arm` or `rate_hz`); `misalign_deg` magnitude of the random
    mounting error about a random axis; `gyro_bias_dps` magnitude of the constant gyroscope
    bias (random direction, per sensor); `noise` white-noise scale (0 = noiseless);
    `mag_disturbance` adds a 20 µT local field during part of the session; `static_s` initial
    calibration pose; `duration_s` truncates (or pads with the static pose) to that many
    seconds of the unit clock; `clock_offset_us` unit clock at session start (random: up to an
    hour of uptime);
    `clock_drift_ppm` unit clock rate error (random within ±100 ppm); `sway_deg` rms-ish
    amplitude of the upper arm's slight shoulder sway (never during the static poses);
    `heading_deg` body facing direction in ENU (random); `joint` "elbow" (the Table 4
    protocol) or "knee", "wrist", "shoulder" (their functional movements,
    `protocol_joints`: sensor 0 on the joint's proximal segment, 1 on the distal one, `arm`
    the side), `movements` which of those ("all", "hinge", "axial", "none").
    """
    if arm not in ("right", "left"):
        raise ValueError(f"arm must be 'right' or 'left', not {arm!r}")
    if rate_hz <= 0:
        raise ValueError(f"rate_hz must be positive, not {rate_hz}")
    proto_seed, param_seed, noise_seed = np.random.SeedSequence(seed).spawn(3)
    if joint == "elbow":
        protocol = build_protocol(
            rng=np.random.default_rng(proto_seed), static_s=static_s, end_static_s=end_static_s
        )
    else:
        protocol = build_joint_protocol(
            joint,
            rng=np.random.default_rng(proto_seed),
            static_s=static_s,
            end_static_s=end_static_s,
            movements=movements,
        )

    # Fixed draw order so each parameter is reproducible whatever the caller overrides.
    prng = np.random.default_rng(param_seed)
    heading = float(prng.uniform(0.0, 360.0))
    mis_axes = _random_unit(prng, 2)
    bias_dirs = _random_unit(prng, 2)
    sway_hz = prng.uniform(0.15, 0.4, 3)
    sway_phase = prng.uniform(0.0, 2 * np.pi, 3)
    offset = int(prng.integers(10**6, 3600 * 10**6))
    drift = float(prng.uniform(-100.0, 100.0))
    dist_dir = _random_unit(prng)
    heading = heading if heading_deg is None else float(heading_deg)
    offset = offset if clock_offset_us is None else int(clock_offset_us)
    drift = drift if clock_drift_ppm is None else float(clock_drift_ppm)

    # The unit samples on its own clock: frame k at offset + k/rate, i.e. true k/rate/(1+drift).
    total_s = protocol.duration_s if duration_s is None else float(duration_s)
    scale = 1.0 + drift * 1e-6
    # `duration_s` counts on the unit clock, so the frame count does not depend on the drift.
    n = round(total_s * rate_hz) + 1
    k = np.arange(n, dtype=np.int64)
    t_us = offset + np.round(k * (1e6 / rate_hz)).astype(np.int64)
    t_s = (k / rate_hz) / scale

    model = ArmModel(
        protocol=protocol,
        arm=arm,
        r_eb=body_frame_facing(np.deg2rad(heading)),
        sway_rad=np.deg2rad(sway_deg) * np.array([1.0, 0.5, 1.0]),
        sway_hz=sway_hz,
        sway_phase=sway_phase,
        joint=joint,
    )
    r_nominal = Rotation.from_euler("XYZ", MOUNT_NOMINAL_DEG, degrees=True)
    r_mis = Rotation.from_rotvec(np.deg2rad(misalign_deg) * mis_axes)
    # Misalignment in the segment frame: the band sits slightly rotated on the limb.
    mounts = [r_mis[i] * r_nominal[i] for i in range(2)]
    gyro_bias = np.deg2rad(gyro_bias_dps) * bias_dirs
    dist = _disturbance(protocol, t_s, dist_dir) if mag_disturbance else np.zeros((n, 3))

    sig = synthesize(
        model=model,
        mounts=mounts,
        t_s=t_s,
        gyro_bias=gyro_bias,
        disturbance_ut=dist,
        noise=noise,
        rng=np.random.default_rng(noise_seed),
    )
    r_upper, r_fore = model.segment_rotations(t_s)
    flex, pron = protocol.angles(t_s)
    jd = JOINTS[joint]
    segments = jd.segments(arm)
    columns = jd.columns(arm)
    angles = {c: np.zeros_like(flex) for c in columns}
    angles[columns[0]], angles[columns[SECOND_MOTION[joint]]] = flex, pron
    return SimSession(
        arm=arm,
        rate_hz=float(rate_hz),
        t_s=t_s,
        t_us=t_us,
        segments=segments,
        segment_quat={segments[0]: from_rotation(r_upper), segments[1]: from_rotation(r_fore)},
        sensor_quat=np.stack([from_rotation(r) for r in sig.sensor_rot]),
        acc=sig.acc,
        gyr=sig.gyr,
        mag=sig.mag,
        mount_nominal_deg=MOUNT_NOMINAL_DEG.copy(),
        mount_true=np.stack([from_rotation(m) for m in mounts]),
        angles=angles,
        phase=protocol.phase(t_s),
        reps=[r for r in protocol.reps if r[2] <= t_s[-1]],
        gyro_bias=gyro_bias,
        heading_deg=heading,
        clock_offset_us=offset,
        clock_drift_ppm=drift,
        mag_disturbed=np.linalg.norm(dist, axis=1) > 0,
        sensor_pos=sig.positions,
        model=model,
    )
