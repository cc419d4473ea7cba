"""A static calibration as fusion publishes it, for the tests that feed kinematics segment
orientations directly (the simulator's segment frames: identity mounts, nothing corrected)."""

from __future__ import annotations

from scipy.spatial.transform import Rotation

from schemas.messages import Calibration, SensorCalibration
from schemas.quat import from_rotation, to_rotation

EYE = ((1, 0, 0), (0, 1, 0), (0, 0, 1))


def identity_static(
    *, site: str, bed: str, t_ns: int, segments, unit: str = "imocap-sim00", **quality
) -> Calibration:
    """An accepted static calibration of `unit`'s sensors 0, 1, ... on `segments`, every
    mount the identity; `quality`: more `SensorCalibration` fields for every sensor (spread,
    gravity residual, ...)."""
    return Calibration(
        site=site,
        bed=bed,
        t_ns=t_ns,
        ok=True,
        method="static",
        sensors=[
            SensorCalibration(
                unit=unit, sensor=i, segment=seg, mount_nominal=(1, 0, 0, 0),
                sensor_to_segment=(1, 0, 0, 0), correction_deg=0.0, acc_mean=(0, 9.8, 0),
                mag_mean=(20, 0, -40), basis=EYE, m_matrix=EYE, gyr_norm_max=0.01,
                acc_std_max=0.01, **quality,
            )
            for i, seg in enumerate(segments)
        ],
    )  # fmt: skip


def long_axis_residual(segment_quat: dict, *, deg: float = 4.0) -> dict:
    """Every segment's orientations (N, 4) with its frame turned `deg` about its long axis (Y,
    vertical in the calibration pose): what a static calibration leaves of a mounting error
    about the long axis, and the functional calibration corrects."""
    err = Rotation.from_euler("y", deg, degrees=True)
    return {seg: from_rotation(to_rotation(q) * err) for seg, q in segment_quat.items()}
