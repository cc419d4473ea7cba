"""The Zenoh key space, built in this one module (documented in docs/keys.md).

Every key starts with `kinestream/<site>/` so that a router can partition by site and access
control can grant a clinic only its own subtree. Per-sample data is keyed by the physical
source (`unit/<unit>/<sensor>`) until fusion assigns it to a patient's bed; from then on it is
keyed by `bed/<bed>`.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

ROOT = "kinestream"

# Identifiers that become key chunks: no '/', '*', '$', '?', '#' or spaces can get in.
ID_PATTERN = r"[A-Za-z0-9_-]{1,64}"
_ID_RE = re.compile(ID_PATTERN)
# A sensor unit's id: the same characters, at most 32 (the IMC1 wire grammar, docs/protocol.md);
# the clinic file and ingest's parser both take it from here.
UNIT_PATTERN = r"[A-Za-z0-9_-]{1,32}"
SENSOR_MAX = 15  # a unit's sensors are numbered 0..15 (IMC1)


def check_id(value: str, *, what: str = "id") -> str:
    """Return `value` if it is a safe key chunk, else raise ValueError naming `what`."""
    if not _ID_RE.fullmatch(value):
        raise ValueError(f"{what} {value!r} must be 1-64 characters of A-Z a-z 0-9 _ -")
    return value


def _site(site: str) -> str:
    return f"{ROOT}/{check_id(site, what='site')}"


# --- live data: bundles (schemas.bundles), one message per drain or pass ---------------------
STAGES = ("raw", "orientation", "segment", "joint")  # publishers: ingest, fusion x2, kinematics


def data(site: str, stage: str, instance: str) -> str:
    """Bundles of one stage from one process instance: `raw` (ingest: imu, device_quat and
    device_euler streams of units), `orientation` (fusion, per unit sensor), `segment`
    (fusion, per bed segment), `joint` (kinematics, per bed joint)."""
    if stage not in STAGES:
        raise ValueError(f"unknown data stage {stage!r} (one of {', '.join(STAGES)})")
    return f"{_site(site)}/data/{stage}/{check_id(instance, what='instance')}"


def data_any(site: str, stage: str = "*") -> str:
    """Every instance's bundles of one stage (or of all stages)."""
    return f"{_site(site)}/data/{stage}/*"


# --- stream names: the MCAP topic of each stream of a bundle, and the per-unit keys -------------
# The recorder files every stream of a bundle under these names (one MCAP channel per stream),
# so a recording lists its sensors, segments and joints as before; only JSON status goes on
# Zenoh under a unit's key (`unit_status`).
def unit_imu(site: str, unit: str, sensor: int | str) -> str:
    """Raw 9-DOF batches (kind R) in SI units: `schemas.batches.IMU`."""
    return f"{_site(site)}/unit/{unit}/{sensor}/imu"


def unit_device_quat(site: str, unit: str, sensor: int | str) -> str:
    """On-board orientation batches (kind Q): `schemas.batches.DEVICE_QUAT`."""
    return f"{_site(site)}/unit/{unit}/{sensor}/quat"


def unit_device_euler(site: str, unit: str, sensor: int | str) -> str:
    """On-board Euler batches (kind E), radians: `schemas.batches.DEVICE_EULER`."""
    return f"{_site(site)}/unit/{unit}/{sensor}/euler"


def unit_status(site: str, unit: str) -> str:
    """Unit status (kind S): `schemas.messages.UnitStatus`."""
    return f"{_site(site)}/unit/{unit}/status"


def unit_orientation(site: str, unit: str, sensor: int | str) -> str:
    """Fused sensor orientation batches (sensor -> ENU): `schemas.batches.ORIENTATION`."""
    return f"{_site(site)}/unit/{unit}/{sensor}/orientation"


def raw_stream_topic(site: str, kind_name: str, unit: str, sensor: int | str) -> str:
    """The topic of a raw stream by its batch kind name: `unit_imu`, `unit_device_quat` or
    `unit_device_euler`."""
    topic = _RAW_TOPICS.get(kind_name)
    if topic is None:
        raise ValueError(f"not a raw stream kind: {kind_name!r}")
    return topic(site, unit, sensor)


_RAW_TOPICS = {"imu": unit_imu, "device_quat": unit_device_quat, "device_euler": unit_device_euler}


# --- per-bed keys and topics, once data is assigned to a patient ------------------------------
def bed_root(site: str, bed: str) -> str:
    return f"{_site(site)}/bed/{check_id(bed, what='bed')}"


def bed_segment(site: str, bed: str, segment: str) -> str:
    """Calibrated segment orientation batches: `schemas.batches.SEGMENT`."""
    return f"{bed_root(site, bed)}/segment/{segment}"


def bed_joint(site: str, bed: str, joint: str) -> str:
    """Joint angle batches, `joint` like `right_elbow`: `schemas.batches.JOINT`."""
    return f"{bed_root(site, bed)}/joint/{joint}"


def bed_calibration(site: str, bed: str) -> str:
    """Calibration results (accepted or refused): `schemas.messages.Calibration`."""
    return f"{bed_root(site, bed)}/calibration"


def bed_calibrate(site: str, bed: str) -> str:
    """Queryable: ask fusion to calibrate a bed now; the reply is a `Calibration`."""
    return f"{bed_root(site, bed)}/calibrate"


def bed_analytics(site: str, bed: str) -> str:
    """Live exercise analytics: `schemas.messages.Analytics`."""
    return f"{bed_root(site, bed)}/analytics"


def bed_event(site: str, bed: str) -> str:
    """Session events (start, stop, calibrated, ...): `schemas.messages.SessionEvent`."""
    return f"{bed_root(site, bed)}/event"


def bed_summary(site: str, bed: str) -> str:
    """End-of-session summary: `schemas.messages.SessionSummary`."""
    return f"{bed_root(site, bed)}/summary"


def bed_any(site: str, bed: str = "*") -> str:
    return f"{_site(site)}/bed/{bed}/**"


def bed_leaf_any(site: str, leaf: str, *, named: bool = False, bed: str = "*") -> str:
    """Selector over one leaf of every bed (or `bed`): e.g. `bed_leaf_any(site, "segment",
    named=True)` for every segment batch of the site, `bed_leaf_any(site, "command")`."""
    return f"{_site(site)}/bed/{bed}/{leaf}" + ("/*" if named else "")


# --- the archive: a clinic's closed session files on their way to the cloud ------------------
# (services/archive, docs/cloud.md): the clinic puts an offer and answers queries for the
# pending list, a file's bytes and the cloud's receipt.
def _archive(site: str) -> str:
    return f"{_site(site)}/archive"


def archive_offer(site: str) -> str:
    """Put by the clinic: an `OfferList` of newly closed files."""
    return f"{_archive(site)}/offer"


def archive_pending(site: str) -> str:
    """Queryable (clinic): the `OfferList` of every file not yet confirmed."""
    return f"{_archive(site)}/pending"


def _archived(bed: str, session_id: str) -> str:
    return f"{check_id(bed, what='bed')}/{check_id(session_id, what='session')}"


def archive_file(site: str, bed: str, session_id: str) -> str:
    """Queryable (clinic): a byte range of one session file."""
    return f"{_archive(site)}/file/{_archived(bed, session_id)}"


def archive_confirm(site: str, bed: str, session_id: str) -> str:
    """Queryable (clinic): takes the cloud's `Receipt` for one file."""
    return f"{_archive(site)}/confirm/{_archived(bed, session_id)}"


def archive_file_any(site: str) -> str:
    return f"{_archive(site)}/file/*/*"


def archive_confirm_any(site: str) -> str:
    return f"{_archive(site)}/confirm/*/*"


def any_site(key_of, sites: str = "*") -> str:
    """A selector over every site (`*`) of a per-site key: `any_site(archive_offer)`."""
    return key_of("SITE").replace("/SITE/", f"/{sites}/", 1)


# --- control and health ------------------------------------------------------------------------
def assignment(site: str) -> str:
    """Queryable on fusion, read-only: GET returns an `AssignmentReply` with the current
    `ClinicConfig` (a query payload changes nothing: the ACL cannot see payloads)."""
    return f"{_site(site)}/control/assignment"


def assignment_set(site: str) -> str:
    """Queryable on fusion: a `ClinicConfig` payload replaces the sensor assignment at run time
    (reply `AssignmentReply`); its own key so that the ACL can give it to operators only."""
    return f"{assignment(site)}/set"


def assignment_current(site: str) -> str:
    """Put by every fusion worker at start and after each change: `AssignmentReply` (ok, the
    `ClinicConfig` in force), for services that follow the assignment."""
    return f"{assignment(site)}/current"


def session_command(site: str, bed: str) -> str:
    """Put a `SessionCommand` (start/stop) for a bed; the recorder and kinematics listen."""
    return f"{bed_root(site, bed)}/command"


def health(site: str, service: str, instance: str) -> str:
    """Per-process health/statistics, once a second: `schemas.messages.*Health`."""
    return f"{_site(site)}/health/{service}/{check_id(instance, what='instance')}"


def health_any(site: str) -> str:
    return f"{_site(site)}/health/**"


def site_all(site: str) -> str:
    return f"{_site(site)}/**"


def parse(key: str) -> dict[str, str]:
    """Split a concrete key into its parts, e.g. {'site':..., 'unit':..., 'sensor':..., 'leaf':...}.

    Raises ValueError for a key outside the kinestream key space, or with a chunk that is no
    identifier of the grammar (`ID_PATTERN`).
    """
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT or not all(map(_ID_RE.fullmatch, parts[1:])):
        # Every chunk of a key is an identifier of the grammar: checked here, once, for every
        # receiver (Zenoh carries chunks such as `a.b` or `..` that no service must act on).
        raise ValueError(f"not a kinestream key: {key!r}")
    out = {"site": parts[1], "scope": parts[2]}
    rest = parts[3:]
    if parts[2] == "unit" and len(rest) >= 2:
        out["unit"] = rest[0]
        if len(rest) == 2:
            out["leaf"] = rest[1]
        else:
            out["sensor"], out["leaf"] = rest[1], rest[2]
    elif parts[2] == "bed" and len(rest) >= 2:
        out["bed"], out["leaf"] = rest[0], rest[1]
        if len(rest) >= 3:
            out["name"] = rest[2]
    elif parts[2] == "data" and len(rest) == 2:
        out["stage"], out["instance"] = rest
    elif parts[2] == "health" and len(rest) == 2:
        out["service"], out["instance"] = rest
    elif parts[2] == "control" and rest:
        out["leaf"] = rest[0]
        if len(rest) >= 2:
            out["name"] = rest[1]  # control/assignment/set, .../current
    else:
        raise ValueError(f"not a kinestream key: {key!r}")
    return out


# --- receivers: what a key means to one service, remembered ------------------------------------
MAX_ROUTES = 100_000  # keys (or stream names) a RouteCache remembers
K = TypeVar("K", bound=Hashable)
V = TypeVar("V")
_MISSING = object()


class RouteCache(Generic[K, V]):
    """`get(key)` is `route(key)` (parse a key or a stream name, look up what it means here),
    computed once per distinct key. At most `max_keys` are kept: keys come from the network,
    so a flood of new ones empties the cache instead of growing it (routes are recomputed, never
    wrong). `clear()` when what the routes depend on changes (a new assignment)."""

    __slots__ = ("_hits", "max_keys", "route")

    def __init__(self, route: Callable[[K], V], *, max_keys: int = MAX_ROUTES) -> None:
        self.route = route
        self.max_keys = max_keys
        self._hits: dict[K, V] = {}

    def get(self, key: K) -> V:
        hit = self._hits.get(key, _MISSING)
        if hit is _MISSING:
            if len(self._hits) >= self.max_keys:
                self._hits.clear()
            hit = self._hits[key] = self.route(key)
        return hit  # type: ignore[return-value]

    def clear(self) -> None:
        self._hits.clear()

    def __len__(self) -> int:
        return len(self._hits)
