"""Initial schema: robots, base models, adapter versions, aliases with history, jobs.

Create Date: 2026-12-13
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision = "0001"
down_revision = None

JSONType = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")


def upgrade() -> None:
    op.create_table(
        "robots",
        sa.Column("id", sa.String(128), nullable=False),
        sa.Column("environment", sa.String(128), nullable=True),
        sa.Column("tags", JSONType, nullable=False),
        sa.Column("created", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_robots"),
    )
    op.create_index("ix_robots_environment", "robots", ["environment"])

    op.create_table(
        "base_models",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("name", sa.String(256), nullable=False),
        sa.Column("version", sa.String(128), nullable=False),
        sa.Column("sha256", sa.String(64), nullable=True),
        sa.Column("created", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_base_models"),
        sa.UniqueConstraint("kind", "name", "version", name="uq_base_models_kind_name_version"),
    )

    op.create_table(
        "adapter_versions",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("robot_id", sa.String(128), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("parent_version", sa.Integer(), nullable=True),
        sa.Column("tasknet_id", sa.Integer(), nullable=True),
        sa.Column("r2snet_id", sa.Integer(), nullable=True),
        sa.Column("dataset_fingerprint", sa.String(128), nullable=True),
        sa.Column("config", JSONType, nullable=False),
        sa.Column("metrics", JSONType, nullable=False),
        sa.Column("artifact_sha256", sa.String(64), nullable=False),
        sa.Column("artifact_size", sa.BigInteger(), nullable=False),
        sa.Column("artifact_uri", sa.Text(), nullable=False),
        sa.Column("created", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_adapter_versions"),
        sa.ForeignKeyConstraint(["robot_id"], ["robots.id"], name="fk_adapter_versions_robot_id_robots"),
        sa.ForeignKeyConstraint(["tasknet_id"], ["base_models.id"], name="fk_adapter_versions_tasknet_id_base_models"),
        sa.ForeignKeyConstraint(["r2snet_id"], ["base_models.id"], name="fk_adapter_versions_r2snet_id_base_models"),
        sa.UniqueConstraint("robot_id", "version", name="uq_adapter_versions_robot_id_version"),
    )
    op.create_index("ix_adapter_versions_artifact_sha256", "adapter_versions", ["artifact_sha256"])

    op.create_table(
        "aliases",
        sa.Column("robot_id", sa.String(128), nullable=False),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("updated", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("robot_id", "name", name="pk_aliases"),
        sa.ForeignKeyConstraint(["robot_id", "version"], ["adapter_versions.robot_id", "adapter_versions.version"],
                                name="fk_aliases_robot_id_version_adapter_versions"),
    )

    op.create_table(
        "alias_history",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("robot_id", sa.String(128), nullable=False),
        sa.Column("alias", sa.String(64), nullable=False),
        sa.Column("from_version", sa.Integer(), nullable=True),
        sa.Column("to_version", sa.Integer(), nullable=True),
        sa.Column("action", sa.String(16), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("created", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_alias_history"),
        sa.ForeignKeyConstraint(["robot_id"], ["robots.id"], name="fk_alias_history_robot_id_robots"),
    )
    op.create_index("ix_alias_history_robot_alias", "alias_history", ["robot_id", "alias", "id"])

    op.create_table(
        "jobs",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("robot_id", sa.String(128), nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("payload", JSONType, nullable=False),
        sa.Column("result", JSONType, nullable=True),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("max_attempts", sa.Integer(), nullable=False),
        sa.Column("worker_id", sa.String(128), nullable=True),
        sa.Column("lease_expiry", sa.DateTime(), nullable=True),
        sa.Column("progress", sa.Float(), nullable=False),
        sa.Column("message", sa.Text(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("created", sa.DateTime(), nullable=False),
        sa.Column("updated", sa.DateTime(), nullable=False),
        sa.Column("finished", sa.DateTime(), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_jobs"),
        sa.ForeignKeyConstraint(["robot_id"], ["robots.id"], name="fk_jobs_robot_id_robots"),
    )
    op.create_index("ix_jobs_robot_id", "jobs", ["robot_id"])


def downgrade() -> None:
    op.drop_index("ix_jobs_robot_id", table_name="jobs")
    op.drop_table("jobs")
    op.drop_index("ix_alias_history_robot_alias", table_name="alias_history")
    op.drop_table("alias_history")
    op.drop_table("aliases")
    op.drop_index("ix_adapter_versions_artifact_sha256", table_name="adapter_versions")
    op.drop_table("adapter_versions")
    op.drop_table("base_models")
    op.drop_index("ix_robots_environment", table_name="robots")
    op.drop_table("robots")
