"""A functional estimate from a single measurement (σ infinite: the first repetition without
usable halves) is no evidence: the quality figure stays finite and its message parses back
(JSON has no infinity: pydantic wrote it as null, and the recorder refused the Analytics)."""

from __future__ import annotations

import math

from schemas.messages import Analytics, from_bytes
from services.kinematics.functional import FunctionalResult, Significance
from services.kinematics.quality import SensorEvidence, joint_quality


def _evidence(segment: str) -> SensorEvidence:
    return SensorEvidence(
        segment=segment,
        samples=240,
        gyr_norm_max_rad_s=0.02,
        acc_std_max=0.03,
        spread_deg=0.4,
        spread_rms_deg=0.2,
        gravity_residual_deg=0.4,
    )


def test_an_infinite_sigma_is_no_evidence_and_the_message_round_trips() -> None:
    one = Significance(value_deg=1.5, sigma_deg=math.inf)  # z 0: not significant
    result = FunctionalResult(
        False, "not significant", heading_upper=one, heading_fore=one, not_significant=True
    )
    q = joint_quality(
        "right_elbow", _evidence("upper_arm"), _evidence("forearm"), functional=result
    )
    assert q.functional_deg is None and q.functional == "not significant"
    assert math.isfinite(q.uncertainty_deg)
    assert math.isclose(q.uncertainty_deg, math.sqrt(2 * 0.2**2 + 2 * 0.4**2), rel_tol=1e-12)
    msg = Analytics(
        site="s", bed="bed-1", t_ns=1, joint="right_elbow", motions=[],
        calibration_quality=q.message(calibration_t_ns=5),
    )  # fmt: skip
    back = from_bytes(Analytics, msg.to_bytes())
    assert back.calibration_quality is not None
    assert back.calibration_quality.uncertainty_deg == q.uncertainty_deg
