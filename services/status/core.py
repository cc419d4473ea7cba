"""Health reports in, a table and the site's problems out (pure: no Zenoh)."""

from __future__ import annotations

from dataclasses import dataclass, field

from schemas import keys
from schemas.archive import ARCHIVE_HEALTH, ArchiveHealth, CloudHealth
from schemas.errors import KinestreamError
from schemas.messages import (
    HEALTH_MESSAGES,
    OPTIONAL_HEALTH_MESSAGES,
    ConsoleHealth,
    FusionHealth,
    IngestHealth,
    KinematicsHealth,
    Message,
    RecorderHealth,
    from_bytes,
)

REQUIRED = HEALTH_MESSAGES  # the services a site must run
SERVICES = {**HEALTH_MESSAGES, **OPTIONAL_HEALTH_MESSAGES}  # what each service reports
# Messages waiting to be written: the recorder cannot keep up (a fifth of its default
# max_queue, past which messages are lost: that is a problem of its own, queue_dropped).
RECORDER_BACKLOG = 10_000


@dataclass
class Status:
    lines: list[str] = field(default_factory=list)  # one per service instance
    problems: list[str] = field(default_factory=list)  # exit code 1
    warnings: list[str] = field(default_factory=list)  # worth a look; exit code 0


def _by_reason(counts: dict[str, int]) -> str:
    """`{"model": 3, "bundle": 1}` as "bundle 1, model 3"."""
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items()) if v)


def _line(service: str, h: Message) -> tuple[str, list[str], list[str]]:
    """What one report says, and what is wrong in it."""
    if isinstance(h, ArchiveHealth | CloudHealth):
        return _archive_line(service, h)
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
        if h.rejected:
            warnings.append(f"fusion {h.instance}: input refused ({_by_reason(h.rejected)})")
        elif h.nonfinite or h.decode_errors:  # a fusion from before `rejected`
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
            warnings.append(
                f"kinematics {h.instance}: input refused ({_by_reason(refused) or 'none'}), "
                f"{h.beds_evicted} beds forgotten to make room"
            )
        for bed_joint, grade in sorted(h.calibration_grades.items()):
            if grade == "poor":  # docs/calibration.md: said before the session is recorded
                bed, _, joint = bed_joint.rpartition("/")
                warnings.append(
                    f"bed {bed}, {joint.replace('_', ' ')}: calibration quality poor "
                    f"(kinematics {h.instance}): recalibrate before recording"
                )
    elif isinstance(h, RecorderHealth):
        text = (
            f"{h.open_sessions} open sessions, {h.closed_files} files closed, "
            f"{h.received} messages, queue {h.queue}"
        )
        if h.failing_beds:  # while it lasts: the data waits in memory, a new file is tried
            beds = ", ".join(h.failing_beds[:10]) + (" ..." if len(h.failing_beds) > 10 else "")
            problems.append(
                f"recorder {h.instance}: cannot write the files of {len(h.failing_beds)} beds "
                f"({beds}; disk full?), {h.held_bytes / 1e6:.1f} MB held in memory, retrying"
            )
        elif h.write_errors:  # over: every sample was kept unless not_written says otherwise
            warnings.append(f"recorder {h.instance}: {h.write_errors} write errors (recovered)")
        if h.not_written:
            problems.append(f"recorder {h.instance}: {h.not_written} messages lost to write errors")
        if h.queue_dropped:
            problems.append(
                f"recorder {h.instance}: {h.queue_dropped} messages lost unrecorded (overloaded)"
            )
        if h.queue > RECORDER_BACKLOG:
            problems.append(f"recorder {h.instance}: {h.queue} messages waiting (disk too slow?)")
        if h.recovered_files:
            warnings.append(f"recorder {h.instance}: recovered {h.recovered_files} torn files")
        if h.rejected:
            warnings.append(
                f"recorder {h.instance}: input refused, not recorded ({_by_reason(h.rejected)})"
            )
    elif isinstance(h, ConsoleHealth):
        text = (
            f"{h.clients} pages, {h.frame_rate_hz:.0f} frames/s, {h.live_rate_hz:.0f} live "
            f"messages/s, zenoh {h.zenoh_routers} routers {h.zenoh_peers} peers"
        )
        if h.decode_errors or h.action_errors:
            warnings.append(
                f"console {h.instance}: {h.decode_errors} unreadable messages, "
                f"{h.action_errors} actions that failed (no fusion answered)"
            )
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
    if _is_cloud_site(reports):  # the cloud's own site: its receiver only
        _optional_status(st, reports)
        return st
    for service in SERVICES:
        mine = {i: h for (s, i), h in sorted(reports.items()) if s == service}
        if not mine and service not in REQUIRED:
            continue  # an optional service (the console) that is not running
        if not mine:
            st.problems.append(f"no {service} is running (no health report)")
            st.lines.append(f"{service:<11} -    not running")
            continue
        for h in mine.values():
            line, problems, warnings = _line(service, h)
            st.lines.append(printable(line))
            st.problems += map(printable, problems)
            st.warnings += map(printable, warnings)
    _optional_status(st, reports)
    return st


# --- the archive and the cloud (schemas.archive): optional services, and sites across the WAN ----
KNOWN = {**SERVICES, **ARCHIVE_HEALTH}  # every health report this tool reads, by service
# Files waiting for the cloud longer than this: the link or the cloud is down (a warning); a
# day: a problem (the clinic's disk keeps every file until the cloud confirms it).
ARCHIVE_LAG_S = 3600.0
ARCHIVE_STUCK_S = 86_400.0


def _ago(t_ns: int | None, now_ns: int) -> str:
    """`now_ns - t_ns` for people (both from one report, so one host's clock)."""
    if t_ns is None:
        return "never"
    s = max(0.0, (now_ns - t_ns) * 1e-9)
    if s < 120:
        return f"{s:.0f} s ago"
    return f"{s / 60:.0f} min ago" if s < 7200 else f"{s / 3600:.1f} h ago"


def _archive_line(service: str, h: ArchiveHealth | CloudHealth) -> tuple[str, list, list]:
    problems: list[str] = []
    warnings: list[str] = []
    if isinstance(h, ArchiveHealth):
        age_s = (h.t_ns - h.oldest_pending_ns) * 1e-9 if h.oldest_pending_ns else 0.0
        text = (
            f"{h.pending_files} files waiting for the cloud ({h.pending_bytes / 1e6:.1f} MB"
            + (f", oldest closed {_ago(h.oldest_pending_ns, h.t_ns)}" if h.pending_files else "")
            + f"), {h.confirmed} confirmed, last transfer {_ago(h.last_served_ns, h.t_ns)}"
        )
        if h.pending_files and age_s > ARCHIVE_STUCK_S:
            problems.append(
                f"archive {h.instance}: {h.pending_files} files waiting for the cloud for "
                f"{age_s / 3600:.0f} h (the clinic keeps them until it confirms: disk space)"
            )
        elif h.pending_files and age_s > ARCHIVE_LAG_S:
            warnings.append(
                f"archive {h.instance}: {h.pending_files} files waiting for the cloud for "
                f"{age_s / 60:.0f} min (is the link or the cloud down?)"
            )
        if h.errors:
            warnings.append(f"archive {h.instance}: {h.errors} failed scans ({h.last_error})")
        if h.refused:
            warnings.append(
                f"archive {h.instance}: {h.refused} files not sent (unreadable or not this "
                "site's sessions; see its log)"
            )
    else:
        cat = "?" if h.catalogue_sessions is None else str(h.catalogue_sessions)
        text = (
            f"{h.archived} archived, {h.repeated} repeated, {h.resumed} resumed, "
            f"{h.bytes_fetched / 1e6:.1f} MB, {h.partial_files} partial, {cat} catalogued, "
            f"{len(h.sites)} sites"
        )
        if h.catalogue_errors:
            problems.append(f"cloud {h.instance}: {h.catalogue_errors} catalogue errors")
        for s in h.sites:
            if s.failures:
                warnings.append(
                    f"cloud {h.instance}: {s.site}: {s.failures} transfers given up for now"
                    + (f" ({s.last_error})" if s.last_error else "")
                )
    return f"{service:<11} {h.instance:<4} {text}", problems, warnings


def cloud_site_lines(h: CloudHealth) -> list[str]:
    """One line per clinic the cloud's receiver knows."""
    return [
        printable(
            f"  {s.site:<16} {s.queued} queued, {s.busy} busy, {s.archived} archived, "
            f"last offer {_ago(s.last_offer_ns, h.t_ns)}, "
            f"last archived {_ago(s.last_archived_ns, h.t_ns)}"
        )
        for s in h.sites
    ]


def _is_cloud_site(reports: dict[tuple[str, str], Message]) -> bool:
    """A site whose only reports are the cloud's receiver: it runs no clinic services."""
    return bool(reports) and all(s == "cloud" for s, _ in reports)


def _optional_status(st: Status, reports: dict[tuple[str, str], Message]) -> None:
    """The archive's and the cloud's lines, where they run (neither is required)."""
    for service in ARCHIVE_HEALTH:
        for (s, _), h in sorted(reports.items()):
            if s != service:
                continue
            line, problems, warnings = _archive_line(service, h)
            st.lines.append(printable(line))
            if isinstance(h, CloudHealth):
                st.lines += cloud_site_lines(h)
            st.problems += map(printable, problems)
            st.warnings += map(printable, warnings)


def decode_health(key: str, payload: bytes) -> tuple[str, str, str, Message] | None:
    """(site, service, instance, report) of one health sample; None for a service this tool
    does not know or a bad report."""
    try:
        parts = keys.parse(key)
        h = from_bytes(KNOWN[parts["service"]], payload)
    except (KinestreamError, KeyError, ValueError):
        return None
    return parts["site"], parts["service"], parts["instance"], h


def health_selectors(sites: list[str], *, all_sites: bool) -> list[str]:
    """What to subscribe to: each site's health, or every site's (`kinestream/*/health/**`:
    behind a clinic router's ACL only the cloud's role may ask that wide)."""
    if all_sites:
        return [keys.any_site(keys.health_any)]
    return [keys.health_any(s) for s in sites]


def sites_status(
    reports: dict[str, dict[tuple[str, str], Message]], *, sites: list[str], all_sites: bool
) -> list[tuple[str, Status]]:
    """Each site's Status: the sites asked for (a silent one has every service missing), and
    with `all_sites` every site heard (none heard: a problem)."""
    names = sorted(set(sites) | (set(reports) if all_sites else set()))
    out = [(s, site_status(reports.get(s, {}))) for s in names]
    if not out:
        out = [("*", Status(problems=["no site reports health (is the link to the sites up?)"]))]
    return out
