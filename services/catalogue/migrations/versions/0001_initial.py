"""The first catalogue schema: sessions and their motions.

Revision ID: 0001
Revises:
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "sessions",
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
        sa.Column("file_size", sa.BigInteger, nullable=False),
        sa.Column("end_reason", sa.String(64), nullable=False),
        sa.Column("summary_source", sa.String(32), nullable=False),
        sa.Column("software_version", sa.String(64), nullable=False),
        sa.Column("archive_path", sa.String(1024), nullable=False),
        sa.Column("archived_ns", sa.BigInteger, nullable=False),
        sa.UniqueConstraint("site", "bed", "session_id", "sha256", name="uq_sessions_key"),
    )
    op.create_index("ix_sessions_start", "sessions", ["start_ns"])
    op.create_index("ix_sessions_site_start", "sessions", ["site", "start_ns"])
    op.create_index("ix_sessions_patient_start", "sessions", ["patient", "start_ns"])
    op.create_table(
        "motions",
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
        sa.Column("counts", sa.Text, nullable=False),
    )
    op.create_index("ix_motions_session", "motions", ["session"])


def downgrade() -> None:
    op.drop_index("ix_motions_session", table_name="motions")
    op.drop_table("motions")
    op.drop_index("ix_sessions_patient_start", table_name="sessions")
    op.drop_index("ix_sessions_site_start", table_name="sessions")
    op.drop_index("ix_sessions_start", table_name="sessions")
    op.drop_table("sessions")
