"""The session catalogue: one schema (SQLAlchemy Core) on SQLite (embedded default) or
PostgreSQL, created and upgraded by the Alembic migrations in `migrations/`.

Exactly once: a session is unique on (site, bed, session_id, sha256); adding it again is a
no-op that returns the existing row's id. Queries by site, patient and start time use indexes
(`ix_sessions_*`), so a filtered listing stays fast at 100,000+ sessions.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import sqlalchemy as sa

from services.catalogue.rows import CatalogueError, MotionRow, SessionRow

# The newest migration (services/catalogue/migrations/versions): a catalogue at this revision
# is opened without loading Alembic at all (it costs ~0.2 s per command).
SCHEMA_REVISION = "0002"
MIGRATIONS = Path(__file__).with_name("migrations")

metadata = sa.MetaData()

sessions = sa.Table(
    "sessions",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("site", sa.String(64), nullable=False),
    sa.Column("bed", sa.String(64), nullable=False),
    sa.Column("session_id", sa.String(64), nullable=False),
    sa.Column("sha256", sa.String(64), nullable=False),
    sa.Column("patient", sa.String(64), nullable=False),
    sa.Column("start_ns", sa.BigInteger, nullable=False),
    sa.Column("end_ns", sa.BigInteger, nullable=False),
    sa.Column("duration_s", sa.Float, nullable=False),
    sa.Column("protocol", sa.String(512), nullable=False),
    sa.Column("calibration_method", sa.String(32)),
    sa.Column("calibration_ok", sa.Boolean),
    sa.Column("calibration_correction_deg", sa.Float),
    sa.Column("calibration_still_rad_s", sa.Float),
    sa.Column("samples", sa.BigInteger, nullable=False),
    sa.Column("lost", sa.BigInteger, nullable=False),
    sa.Column("loss_ratio", sa.Float),  # None: no raw sample channel recorded
    sa.Column("dropped", sa.BigInteger, nullable=False),
    sa.Column("loss_detail", sa.Text, nullable=False, server_default="{}"),  # JSON (0002)
    sa.Column("file_size", sa.BigInteger, nullable=False),
    sa.Column("end_reason", sa.String(64), nullable=False),
    sa.Column("summary_source", sa.String(32), nullable=False),
    sa.Column("software_version", sa.String(64), nullable=False),
    sa.Column("archive_path", sa.String(1024), nullable=False),
    sa.Column("archived_ns", sa.BigInteger, nullable=False),
    sa.UniqueConstraint("site", "bed", "session_id", "sha256", name="uq_sessions_key"),
    sa.Index("ix_sessions_start", "start_ns"),
    sa.Index("ix_sessions_site_start", "site", "start_ns"),
    sa.Index("ix_sessions_patient_start", "patient", "start_ns"),
)

motions = sa.Table(
    "motions",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column(
        "session",
        sa.Integer,
        sa.ForeignKey("sessions.id", ondelete="CASCADE", name="fk_motions_session"),
        nullable=False,
    ),
    sa.Column("joint", sa.String(64), nullable=False),
    sa.Column("column", sa.String(128), nullable=False),
    sa.Column("min_deg", sa.Float, nullable=False),
    sa.Column("max_deg", sa.Float, nullable=False),
    sa.Column("rom_deg", sa.Float, nullable=False),
    sa.Column("peak_velocity_deg_s", sa.Float, nullable=False),
    sa.Column("repetitions", sa.Integer, nullable=False),
    sa.Column("counts", sa.Text, nullable=False),  # JSON: exercise -> repetitions
    sa.Index("ix_motions_session", "session"),
)

SESSION_COLUMNS = [c.name for c in sessions.columns if c.name != "id"]
_NAMES = tuple(c.name for c in sessions.columns)  # the order of `select(sessions)` rows


@dataclass(frozen=True)
class Stored:
    """A catalogued session: its row, where the file is in the archive and when it came."""

    id: int
    row: SessionRow
    archive_path: str
    archived_ns: int


def default_url(archive_dir: str | Path) -> str:
    return f"sqlite:///{Path(archive_dir) / 'catalogue.sqlite'}"


def _engine(url: str) -> sa.Engine:
    if url.startswith("postgresql://"):  # the psycopg 3 driver, not psycopg2
        url = "postgresql+psycopg://" + url.removeprefix("postgresql://")
    if url.startswith("sqlite"):
        path = url.split("///", 1)[-1]
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        eng = sa.create_engine(url, connect_args={"timeout": 30, "check_same_thread": False})

        @sa.event.listens_for(eng, "connect")
        def _pragmas(dbapi_conn, _record) -> None:
            cur = dbapi_conn.cursor()
            # WAL: `kinestream sessions` reads while the receiver writes.
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        return eng
    return sa.create_engine(url, pool_pre_ping=True)


def _revision(conn: sa.Connection) -> str | None:
    if not sa.inspect(conn).has_table("alembic_version"):
        return None
    return conn.execute(sa.text("SELECT version_num FROM alembic_version")).scalar()


def migrate(engine: sa.Engine, *, revision: str = "head") -> None:
    """Bring the catalogue to `revision` with Alembic (creates it when empty)."""
    quiet = logging.getLogger("alembic")
    if quiet.level == logging.NOTSET:  # it logs its plugins at import; one line of ours is enough
        quiet.setLevel(logging.WARNING)
    from alembic import command
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        before = _revision(conn)
        command.upgrade(cfg, revision)
        after = _revision(conn)
    if before != after:
        logging.getLogger("kinestream.catalogue").info(
            "catalogue %s migrated from %s to %s", engine.url.render_as_string(), before, after
        )


def _motion_row(m) -> MotionRow:
    return MotionRow(
        joint=m.joint,
        column=m.column,
        min_deg=m.min_deg,
        max_deg=m.max_deg,
        rom_deg=m.rom_deg,
        peak_velocity_deg_s=m.peak_velocity_deg_s,
        repetitions=m.repetitions,
        counts=json.loads(m.counts),
    )


class Catalogue:
    """The catalogue at `url` (SQLAlchemy URL: `sqlite:///path`, `postgresql://...`)."""

    def __init__(self, url: str, *, create: bool = True) -> None:
        self.url = url
        if not create and url.startswith("sqlite:///") and not Path(url[10:]).exists():
            raise CatalogueError(f"no catalogue at {url[10:]}")
        try:
            self.engine = _engine(url)
            with self.engine.connect() as conn:
                rev = _revision(conn)
        except sa.exc.SQLAlchemyError as err:
            raise CatalogueError(f"cannot open the catalogue {self.safe_url}: {err}") from None
        if rev != SCHEMA_REVISION:
            if rev is None and not create:
                raise CatalogueError(f"no catalogue at {self.safe_url}")
            migrate(self.engine)

    @property
    def safe_url(self) -> str:
        """The URL without its password (for messages)."""
        try:
            return sa.make_url(self.url).render_as_string(hide_password=True)
        except sa.exc.ArgumentError:
            return "<invalid url>"

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> Catalogue:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- writing -------------------------------------------------------------------------------
    def add(self, row: SessionRow, *, archive_path: str, archived_ns: int) -> tuple[int, bool]:
        """Catalogue a session once: returns (id, True) if added, (existing id, False) if it was
        already there (same site, bed, session and checksum)."""
        values = {c: getattr(row, c) for c in SESSION_COLUMNS if hasattr(row, c)}
        values["loss_detail"] = json.dumps(row.loss_detail, sort_keys=True)
        values.update(archive_path=archive_path, archived_ns=archived_ns)
        with self.engine.begin() as conn:
            found = self._find(conn, row.key)
            if found is not None:
                return found, False
            try:
                with conn.begin_nested():
                    sid = conn.execute(sessions.insert().values(**values)).inserted_primary_key[0]
                    if row.motions:
                        conn.execute(
                            motions.insert(),
                            [
                                {
                                    "session": sid,
                                    "joint": m.joint,
                                    "column": m.column,
                                    "min_deg": m.min_deg,
                                    "max_deg": m.max_deg,
                                    "rom_deg": m.rom_deg,
                                    "peak_velocity_deg_s": m.peak_velocity_deg_s,
                                    "repetitions": m.repetitions,
                                    "counts": json.dumps(m.counts, sort_keys=True),
                                }
                                for m in row.motions
                            ],
                        )
            except sa.exc.IntegrityError:  # a concurrent writer added it first
                found = self._find(conn, row.key)
                if found is None:
                    raise
                return found, False
        return int(sid), True

    @staticmethod
    def _find(conn: sa.Connection, key: tuple[str, str, str, str]) -> int | None:
        site, bed, session_id, sha = key
        c = sessions.c
        return conn.execute(
            sa.select(c.id).where(
                c.site == site, c.bed == bed, c.session_id == session_id, c.sha256 == sha
            )
        ).scalar()

    def find(self, key: tuple[str, str, str, str]) -> Stored | None:
        """The catalogued session with this (site, bed, session_id, sha256), or None."""
        site, bed, session_id, sha = key
        c = sessions.c
        q = sa.select(sessions).where(
            c.site == site, c.bed == bed, c.session_id == session_id, c.sha256 == sha
        )
        with self.engine.connect() as conn:
            r = conn.execute(q).first()
            if r is None:
                return None
            ms = conn.execute(
                sa.select(motions).where(motions.c.session == r.id).order_by(motions.c.id)
            )
            return self._stored(r, [_motion_row(m) for m in ms])

    def has(self, key: tuple[str, str, str, str]) -> bool:
        with self.engine.connect() as conn:
            return self._find(conn, key) is not None

    # --- reading -------------------------------------------------------------------------------
    def query(
        self,
        *,
        site: str | None = None,
        patient: str | None = None,
        bed: str | None = None,
        since_ns: int | None = None,
        until_ns: int | None = None,
        limit: int | None = None,
        with_motions: bool = False,
    ) -> list[Stored]:
        """Sessions matching every given filter, oldest first (start in [since, until))."""
        c = sessions.c
        q = sa.select(sessions)
        if site is not None:
            q = q.where(c.site == site)
        if patient is not None:
            q = q.where(c.patient == patient)
        if bed is not None:
            q = q.where(c.bed == bed)
        if since_ns is not None:
            q = q.where(c.start_ns >= since_ns)
        if until_ns is not None:
            q = q.where(c.start_ns < until_ns)
        q = q.order_by(c.start_ns, c.id)
        if limit:
            # The newest `limit`, still listed oldest first.
            q = q.order_by(None).order_by(c.start_ns.desc(), c.id.desc()).limit(limit)
        with self.engine.connect() as conn:
            rows = conn.execute(q).all()
            if limit:
                rows.reverse()
            by_session: dict[int, list[MotionRow]] = {}
            if with_motions and rows:
                # The same selection as a subquery (no list of ids to bind and compile).
                ids = q.with_only_columns(c.id).subquery()
                mq = sa.select(motions).join(ids, motions.c.session == ids.c.id)
                for m in conn.execute(mq.order_by(motions.c.id)):
                    by_session.setdefault(m.session, []).append(_motion_row(m))
        return [self._stored(r, by_session.get(r[0], [])) for r in rows]

    def count(self) -> int:
        with self.engine.connect() as conn:
            return int(conn.execute(sa.select(sa.func.count()).select_from(sessions)).scalar())

    @staticmethod
    def _stored(r, motion_rows: Sequence[MotionRow]) -> Stored:
        # Positional, not getattr per column: a Row's attribute access costs ~1 µs each.
        fields = dict(zip(_NAMES, r, strict=True))
        sid = fields.pop("id")
        archive_path, archived_ns = fields.pop("archive_path"), fields.pop("archived_ns")
        fields["loss_detail"] = json.loads(fields["loss_detail"] or "{}")
        return Stored(
            id=sid,
            row=SessionRow(**fields, motions=tuple(motion_rows)),
            archive_path=archive_path,
            archived_ns=archived_ns,
        )

    def add_many(self, rows: Iterable[tuple[SessionRow, str, int]]) -> int:
        """Bulk load (benchmarks, imports): (row, archive_path, archived_ns); returns added."""
        n = 0
        for row, path, t in rows:
            n += self.add(row, archive_path=path, archived_ns=t)[1]
        return n
