"""Health reports in, a table and the site's problems out (pure: no Zenoh)."""

from __future__ import annotations

from dataclasses import dataclass, field

from schemas.messages import (
    HEALTH_MESSAGES,
    FusionHealth,
    IngestHealth,
    KinematicsHealth,
    Message,
    RecorderHealth,
)

SERVICES = HEALTH_MESSAGES  # the services a site must run, and what each reports
# Messages waiting to be written: the recorder cannot keep up (a fifth of its default
# max_queue, past which messages are lost: that is a problem of its own, queue_dropped).
RECORDER_BACKLOG = 10_000


@dataclass
class Status:
    lines: list[str] = field(default_factory=list)  # one per service instance
    problems: list[str] = field(default_factory=list)  # exit code 1
    warnings: list[str] = field(default_factory=list)  # worth a look; exit code 0


def _line(service: str, h: Message) -> tuple[str, list[str], list[str]]:
    """What one report says, and what is wrong in it."""
    problems: list[str] = []
    warnings: list[str] = []
    if isinstance(h, IngestHealth):
        lost = sum(s.lost for s in h.sensors)
        rejected = sum(h.rejected.values())
        text = (
            f"{len(h.sensors)} sensors, {h.records} records, {lost} lost, {rejected} rejected, "
            f"up {h.uptime_s:.0f} s"
        )
        if h.publish_errors:
            problems.append(f"ingest {h.instance}: {h.publish_errors} publish errors")
        if h.rx_dropped > 0:  # raw data lost on this host: the recordings have holes
            problems.append(
                f"ingest {h.instance}: the host dropped {h.rx_dropped} datagrams before ingest "
                "read them (overloaded: fewer beds per host, or more cores)"
            )
        if rejected:
            top = max(h.rejected, key=h.rejected.__getitem__)
            warnings.append(f"ingest {h.instance}: {rejected} records rejected (mostly {top})")
        if h.evicted:
            warnings.append(
                f"ingest {h.instance}: {h.evicted} idle sensors dropped from a full sensor table"
            )
    elif isinstance(h, FusionHealth):
        text = (
            f"{h.sensors} sensors, {h.samples_in} samples in, {h.samples_out} out, "
            f"{h.resyncs} resyncs, {h.resets} resets"
        )
        if h.unassigned_units:
            warnings.append(
                f"fusion {h.instance}: {h.unassigned} samples from units no bed claims: "
                + ", ".join(h.unassigned_units)
            )
        if h.queue_dropped:
            problems.append(
                f"fusion {h.instance}: {h.queue_dropped} input messages lost (overloaded)"
            )
        if h.nonfinite or h.decode_errors:
            warnings.append(
                f"fusion {h.instance}: {h.decode_errors} undecodable messages, {h.nonfinite} "
                "records with NaN or infinity (not from ingest)"
            )
    elif isinstance(h, KinematicsHealth):
        text = f"{h.segments_in} segment samples in, {h.angles_out} angles out"
        if h.queue_dropped:
            problems.append(
                f"kinematics {h.instance}: {h.queue_dropped} input messages lost (overloaded)"
            )
        if h.decode_errors or h.invalid:
            warnings.append(
                f"kinematics {h.instance}: {h.decode_errors} undecodable messages, "
                f"{h.invalid} segment samples that are no rotation"
            )
        refused = {k: v for k, v in h.rejected.items() if v and k != "invalid"}
        if refused or h.beds_evicted:
            detail = ", ".join(f"{k} {v}" for k, v in sorted(refused.items()))
            warnings.append(
                f"kinematics {h.instance}: input refused ({detail or 'none'}), "
                f"{h.beds_evicted} beds forgotten to make room"
            )
    elif isinstance(h, RecorderHealth):
        text = (
            f"{h.open_sessions} open sessions, {h.closed_files} files closed, "
            f"{h.received} messages, queue {h.queue}"
        )
        if h.write_errors:
            problems.append(f"recorder {h.instance}: {h.write_errors} write errors")
        if h.queue_dropped:
            problems.append(
                f"recorder {h.instance}: {h.queue_dropped} messages lost unrecorded (overloaded)"
            )
        if h.queue > RECORDER_BACKLOG:
            problems.append(f"recorder {h.instance}: {h.queue} messages waiting (disk too slow?)")
        if h.recovered_files:
            warnings.append(f"recorder {h.instance}: recovered {h.recovered_files} torn files")
    else:  # pragma: no cover - SERVICES lists every kind
        text = ""
    return f"{service:<11} {h.instance:<4} {text}", problems, warnings


def printable(text: str) -> str:
    """`text` with every character a terminal would act on (ESC and the other C0/C1 controls,
    DEL, bidirectional overrides, line separators) written as its escape: unit ids, instance
    names and reasons come from the bus, and a forged one must not drive the operator's
    terminal."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode() for c in text)


def site_status(reports: dict[tuple[str, str], Message]) -> Status:
    """The latest report per (service, instance), each heard live (every process reports once
    a second, so a silent one is simply absent) -> the table and what is wrong. The reports'
    own `t_ns` are not compared with this host's clock: another host's clock may be off."""
    st = Status()
    for service in SERVICES:
        mine = {i: h for (s, i), h in sorted(reports.items()) if s == service}
        if not mine:
            st.problems.append(f"no {service} is running (no health report)")
            st.lines.append(f"{service:<11} -    not running")
            continue
        for h in mine.values():
            line, problems, warnings = _line(service, h)
            st.lines.append(printable(line))
            st.problems += map(printable, problems)
            st.warnings += map(printable, warnings)
    return st
