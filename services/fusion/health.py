"""Fusion's health report: what came in, went out, and what was refused, by reason."""

from __future__ import annotations

from typing import TYPE_CHECKING

from schemas.messages import FusionHealth

if TYPE_CHECKING:
    from services.fusion.engine import FusionEngine


def fusion_health(
    engine: FusionEngine, now_ns: int, *, queue_dropped: int = 0, failures: int = 0
) -> FusionHealth:
    """`FusionHealth` of one worker; `queue_dropped`: bundles the edge's queue refused;
    `failures`: the edge's handler calls that raised."""
    c = engine.bank.counters()
    intake = engine.intake
    rejected = dict(engine.refusals.counts)
    for reason, n in (
        ("bundle", intake.decode_errors),  # undecodable, a stream of another kind or name
        ("nonfinite", engine.fusion_pass.nonfinite),  # NaN, infinity or a time out of range
        ("error", failures),
    ):
        if n:
            rejected[reason] = n
    return FusionHealth(
        site=engine.site,
        instance=engine.settings.instance,
        t_ns=now_ns,
        samples_in=intake.samples_in,
        samples_out=engine.fusion_pass.samples_out,
        unassigned=intake.unassigned,
        unassigned_units=sorted(intake.unassigned_units),
        resyncs=c["resyncs"],
        resets=c["resets"],
        late_dropped=c["late_dropped"],
        decode_errors=intake.decode_errors,
        nonfinite=engine.fusion_pass.nonfinite,
        sensors=len(engine.bank.streams),
        queue_dropped=queue_dropped,
        rejected=dict(sorted(rejected.items())),
    )
