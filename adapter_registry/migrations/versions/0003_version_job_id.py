"""The job that registered each version, unique: one version per adaptation job.

A worker killed after registering a version and before completing its job left the job to be
claimed again, and the rerun registered a second version of the same upload. 0003 records the
registering job on the version (``adapter_versions.job_id``, NULL for versions registered by
hand or before this revision) under a unique index, so a rerun finds the version its dead
attempt registered instead of adding another, and the database refuses a second one.

Create Date: 2026-12-15
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"


def upgrade() -> None:
    # Plain ADD COLUMN (nullable, no default): in place on SQLite, no table copy (see 0002).
    op.add_column("adapter_versions", sa.Column("job_id", sa.Integer(), nullable=True))
    # NULLs are distinct in a unique index on both SQLite and PostgreSQL: only job ids are unique.
    op.create_index("ix_adapter_versions_job_id", "adapter_versions", ["job_id"], unique=True)


def downgrade() -> None:
    op.drop_index("ix_adapter_versions_job_id", table_name="adapter_versions")
    op.drop_column("adapter_versions", "job_id")
