"""Dataset lineage: every labelled upload of a robot as a dataset version (content hash,
counts, parent, held-out frames, whether a promoted champion made its held-out share trusted),
and which datasets each adapter version was trained on (fleet/services/worker.py records
both; docs/adaptation.md says why the trusted frames matter). Both are new tables: nothing
existing is rewritten.

Create Date: 2026-12-18
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

JSONType = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")
revision = "0005"
down_revision = "0004"


def upgrade() -> None:
    op.create_table(
        "datasets",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("robot_id", sa.String(128), nullable=False),
        sa.Column("fingerprint", sa.String(64), nullable=False),
        sa.Column("parent_id", sa.Integer(), nullable=True),
        sa.Column("n_images", sa.Integer(), nullable=False),
        sa.Column("boxes_per_class", JSONType, nullable=False),
        sa.Column("heldout", JSONType, nullable=False),
        sa.Column("blobs", JSONType, nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=True),
        sa.Column("trusted_version", sa.Integer(), nullable=True),
        sa.Column("created", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["robot_id"], ["robots.id"], name="fk_datasets_robot_id_robots"),
        sa.ForeignKeyConstraint(["parent_id"], ["datasets.id"], name="fk_datasets_parent_id_datasets"),
        sa.PrimaryKeyConstraint("id", name="pk_datasets"),
        sa.UniqueConstraint("robot_id", "fingerprint", name="uq_datasets_robot_id_fingerprint"),
    )
    op.create_index("ix_datasets_robot_id", "datasets", ["robot_id"])
    op.create_table(
        "version_datasets",
        sa.Column("robot_id", sa.String(128), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("dataset_id", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(["dataset_id"], ["datasets.id"], name="fk_version_datasets_dataset_id_datasets"),
        sa.PrimaryKeyConstraint("robot_id", "version", "dataset_id", name="pk_version_datasets"),
    )


def downgrade() -> None:
    op.drop_table("version_datasets")
    op.drop_index("ix_datasets_robot_id", table_name="datasets")
    op.drop_table("datasets")
