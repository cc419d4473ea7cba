"""Which bed a key belongs to, and when each bed's recording session starts and ends (pure core).

Session life cycle per bed (times are the recorder's monotonic clock, seconds):

    IDLE --first data / start command--> RECORDING --stop command--> STOPPING
    RECORDING --idle_timeout_s without data--> IDLE        (file closed, reason "idle")
    RECORDING --session summary arrives--> IDLE            (file closed, reason "summary")
    STOPPING --summary arrives or summary_grace_s passes--> HELD   (file closed, reason "stop")
    HELD --start command--> RECORDING;  HELD --idle_timeout_s without data--> IDLE

A stop command holds the bed (HELD) while its sensors keep streaming, so that "stop" really
stops; data resumes a new session only after a pause of `idle_timeout_s` or a start command.
STOPPING waits briefly for kinematics' summary so that it lands in the session it belongs to.
"""

from __future__ import annotations

import re
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

from schemas import keys
from schemas.config import ClinicConfig
from schemas.errors import MessageDecodeError
from schemas.keys import ID_PATTERN, RouteCache
from schemas.messages import AssignmentReply, SessionCommand, from_bytes

ALL_ACTIVE = "*"  # route marker: a site-wide message (health) goes to every active session
_SESSION_ID_RE = re.compile(ID_PATTERN)


def new_session_id(*, now_s: float | None = None) -> str:
    """`20261212T071755Z-1a2b3c`: UTC start time plus 6 random hex digits."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(time.time() if now_s is None else now_s))
    return f"{stamp}-{secrets.token_hex(3)}"


def valid_session_id(value: str | None) -> bool:
    """A session id becomes a file name: only key-chunk characters, at most 64."""
    return value is not None and bool(_SESSION_ID_RE.fullmatch(value))


# --- routing -----------------------------------------------------------------------------------
class BedRouter:
    """Maps a concrete Zenoh key to the beds whose session records it (cached per key).

    Unit data goes to the bed that claims (unit, sensor) in the clinic configuration; a unit's
    status goes to every bed using one of its sensors; health goes to all active sessions;
    unclaimed unit data goes nowhere (fusion drops it too)."""

    def __init__(
        self,
        *,
        site: str,
        config: ClinicConfig | None,
        beds: list[str] | tuple[str, ...] = (),
        owns: Callable[[str], bool] | None = None,
    ) -> None:
        """beds: record only these (empty: all); owns: this worker's share of the beds."""
        self.site = site
        self.subset = frozenset(beds)
        self._owns = owns
        self._cache: RouteCache[str, tuple[str, ...]] = RouteCache(self._route)
        self.set_config(config)

    def set_config(self, config: ClinicConfig | None) -> None:
        self.config = config
        sensors = config.sensor_map() if config is not None else {}
        # Keyed by the sensor as a key spells it (the parsed key's text).
        self._sensor = {(unit, str(sensor)): bed.id for (unit, sensor), (bed, _) in sensors.items()}
        self._unit: dict[str, list[str]] = {}
        for (unit, _), (bed, _) in sensors.items():
            beds = self._unit.setdefault(unit, [])
            if bed.id not in beds:
                beds.append(bed.id)
        self._beds = {b.id for b in config.beds} if config is not None else set()
        self._cache.clear()

    def _wanted(self, bed: str) -> bool:
        return (not self.subset or bed in self.subset) and (self._owns is None or self._owns(bed))

    def beds_for(self, key: str) -> tuple[str, ...]:
        return self._cache.get(key)

    def _route(self, key: str) -> tuple[str, ...]:
        try:
            parts = keys.parse(key)
        except ValueError:
            return ()
        if parts["site"] != self.site:
            return ()
        scope = parts["scope"]
        if scope == "bed":
            bed = parts["bed"]
            # With a clinic file, only its beds: a bed id anyone can put on the bus must not
            # open a file (and a file descriptor) of its own.
            known = self.config is None or bed in self._beds
            return (bed,) if known and self._wanted(bed) else ()
        if scope == "unit":
            if "sensor" in parts:
                bed = self._sensor.get((parts["unit"], parts["sensor"]))
                return (bed,) if bed is not None and self._wanted(bed) else ()
            return tuple(b for b in self._unit.get(parts["unit"], ()) if self._wanted(b))
        if scope == "health":
            return (ALL_ACTIVE,)
        return ()


def assignment_from(payload: bytes, *, site: str) -> ClinicConfig | None:
    """The sensor assignment in force that fusion's `AssignmentReply` carries (published on
    `keys.assignment_current`, or its reply to a get of `keys.assignment`), if this recorder
    can route by it: None for another site's, or an empty one (a fusion started without a
    clinic file, waiting for `assign --set`, would route nothing: keep ours), or a bad payload."""
    try:
        config = from_bytes(AssignmentReply, payload).config
    except MessageDecodeError:
        return None
    if config is None or config.site != site or not config.beds:
        return None
    return config


# --- session state machine ---------------------------------------------------------------------
class State(Enum):
    IDLE = "idle"
    RECORDING = "recording"
    STOPPING = "stopping"
    HELD = "held"


@dataclass(frozen=True)
class Open:
    bed: str
    session_id: str
    trigger: str  # "data" or "command"


@dataclass(frozen=True)
class Close:
    bed: str
    session_id: str
    reason: str  # "idle", "stop", "summary", "restart", "shutdown"


Action = Open | Close


@dataclass
class BedState:
    state: State = State.IDLE
    session_id: str | None = None
    last_data_s: float = 0.0
    stop_deadline_s: float = 0.0
    dropped: int = 0  # data messages that arrived while HELD


@dataclass
class SessionManager:
    """Per-bed session state; every method returns the file actions to perform, in order."""

    idle_timeout_s: float = 10.0
    summary_grace_s: float = 2.0
    id_factory: Callable[[], str] = new_session_id
    beds: dict[str, BedState] = field(default_factory=dict)

    def _bed(self, bed: str) -> BedState:
        st = self.beds.get(bed)
        if st is None:
            st = self.beds[bed] = BedState()
        return st

    def active(self, bed: str) -> str | None:
        """The session id being written for `bed` (RECORDING or STOPPING), else None."""
        st = self.beds.get(bed)
        if st is not None and st.state in (State.RECORDING, State.STOPPING):
            return st.session_id
        return None

    def active_beds(self) -> list[str]:
        return [b for b, st in self.beds.items() if st.state in (State.RECORDING, State.STOPPING)]

    def _open(self, bed: str, st: BedState, sid: str | None, trigger: str, now: float) -> Open:
        st.state = State.RECORDING
        st.session_id = sid if valid_session_id(sid) else self.id_factory()
        st.last_data_s = now
        return Open(bed, st.session_id, trigger)

    def _close(self, bed: str, st: BedState, reason: str, then: State) -> Close:
        sid = st.session_id or ""
        st.state = then
        st.session_id = None
        return Close(bed, sid, reason)

    def on_data(self, bed: str, now: float) -> list[Action]:
        st = self._bed(bed)
        if st.state is State.IDLE:
            return [self._open(bed, st, None, "data", now)]
        st.last_data_s = now
        if st.state is State.HELD:
            st.dropped += 1
        return []

    def note_data(self, beds: list[str], now: float) -> None:
        """`on_data` of beds recording (their session open): no actions, only the time."""
        states = self.beds
        for bed in beds:
            states[bed].last_data_s = now

    def on_command(self, bed: str, cmd: SessionCommand, now: float) -> list[Action]:
        st = self._bed(bed)
        out: list[Action] = []
        if cmd.action == "start":
            if st.state in (State.RECORDING, State.STOPPING):
                if cmd.session_id is not None and cmd.session_id == st.session_id:
                    st.state = State.RECORDING  # a repeated start keeps the session
                    return []
                out.append(self._close(bed, st, "restart", State.IDLE))
            out.append(self._open(bed, st, cmd.session_id, "command", now))
            return out
        # stop
        if st.state is State.RECORDING:
            st.state = State.STOPPING
            st.stop_deadline_s = now + self.summary_grace_s
        elif st.state is State.IDLE:
            st.state = State.HELD
            st.last_data_s = now
        return out

    def on_summary(self, bed: str, now: float) -> list[Action]:
        st = self._bed(bed)
        if st.state is State.RECORDING:
            return [self._close(bed, st, "summary", State.IDLE)]
        if st.state is State.STOPPING:
            return [self._close(bed, st, "stop", State.HELD)]
        return []

    def tick(self, now: float) -> list[Action]:
        out: list[Action] = []
        for bed, st in self.beds.items():
            idle = now - st.last_data_s > self.idle_timeout_s
            if st.state is State.RECORDING and idle:
                out.append(self._close(bed, st, "idle", State.IDLE))
            elif st.state is State.STOPPING and now >= st.stop_deadline_s:
                out.append(self._close(bed, st, "stop", State.HELD))
            elif st.state is State.HELD and idle:
                st.state = State.IDLE
        return out

    def close_all(self, reason: str = "shutdown") -> list[Action]:
        return [
            self._close(bed, st, reason, State.IDLE)
            for bed, st in self.beds.items()
            if st.state in (State.RECORDING, State.STOPPING)
        ]
