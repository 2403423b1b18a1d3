"""Artifacts in the registry database: content-addressed blobs and adapter signatures.

With ``artifact_root = "registry"`` (or a database URL) the artifact store keeps each blob in
``artifact_blobs`` (BLOB on SQLite, bytea on PostgreSQL) under its sha256, so workers and the
orchestrator on different hosts share adapters and accepted uploads through the database they
already reach, with no shared folder (adapter_registry/db_artifacts.py). ``artifact_signatures``
holds the fleet signature of each adapter version (fleet/security/signatures.py) for the same
reason. Both are new tables: nothing existing is rewritten.

Create Date: 2026-12-15
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"


def upgrade() -> None:
    op.create_table(
        "artifact_blobs",
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("size", sa.BigInteger(), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.Column("created", sa.DateTime(), nullable=False),
        sa.Column("touched", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("sha256", name="pk_artifact_blobs"),
    )
    op.create_table(
        "artifact_signatures",
        sa.Column("robot_id", sa.String(128), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("signature", sa.Text(), nullable=False),
        sa.PrimaryKeyConstraint("robot_id", "version", name="pk_artifact_signatures"),
    )


def downgrade() -> None:
    op.drop_table("artifact_signatures")
    op.drop_table("artifact_blobs")
