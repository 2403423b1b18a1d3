"""Per-robot version counter and the job-claim index.

0001 numbered versions as MAX(version) + 1, which needs a table-level lock to be safe and can
reuse a number after the newest version is deleted. 0002 adds ``robots.last_version``, a
counter incremented under the robot row's write lock (so PostgreSQL writers of different
robots never wait for each other), backfilled from the versions already stored. It also adds
the (state, lease_expiry) index the job-claim query filters on.

Create Date: 2026-12-13
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"


def upgrade() -> None:
    # Plain ADD COLUMN (no batch table copy: on SQLite that would drop and recreate "robots",
    # which the other tables' foreign keys forbid). A literal default keeps it in place.
    op.add_column("robots", sa.Column("last_version", sa.Integer(), nullable=False, server_default="0"))
    op.execute(
        "UPDATE robots SET last_version = COALESCE("
        "(SELECT MAX(v.version) FROM adapter_versions v WHERE v.robot_id = robots.id), 0)"
    )
    op.create_index("ix_jobs_state_lease_expiry", "jobs", ["state", "lease_expiry"])


def downgrade() -> None:
    op.drop_index("ix_jobs_state_lease_expiry", table_name="jobs")
    op.drop_column("robots", "last_version")  # SQLite >= 3.35 drops a column in place
