"""The orchestrator's answer on keys.adapter_versions(robot): the versions the registry lists.

A robot checks every adapter it is about to install against this list (robot_agent/
adapter_trust.py): a version that was signed but never registered for it, or whose sha256
differs from the registry's, is refused. Only the orchestrator may declare this queryable (the
router's access control, fleet/security/access_control.py).
"""
from __future__ import annotations

import logging
from typing import Any

from perception_common.transport import keys, wire

__all__ = ["MAX_LISTED", "answer_versions"]

log = logging.getLogger("fleet.services.adapter_listing")
MAX_LISTED = 200  # newest versions listed (a robot only installs versions newer than its own)


def answer_versions(store: Any, query: Any) -> None:
    """Reply to one AdapterVersionsQuery with an AdapterVersionList or an ErrorReply."""
    with query:
        try:
            robot = keys.robot_from_key(str(query.key_expr))
            payload = query.payload
            msg = wire.decode(b"" if payload is None else payload.to_bytes(), wire.AdapterVersionsQuery)
            if msg.robot_id != robot:
                raise wire.WireError(f"query for robot {msg.robot_id!r} sent on {robot!r}'s key")
            items = store.list_versions(robot, page_size=MAX_LISTED).items
            listed = [{"version": int(v.version), "sha256": v.artifact_sha256} for v in items]
            query.reply(query.key_expr, wire.encode(wire.AdapterVersionList(robot, listed)))
        except wire.WireError as e:
            query.reply_err(wire.encode(wire.ErrorReply(e.code, str(e))))
        except LookupError as e:  # registry NotFound family: an unknown robot
            query.reply_err(wire.encode(wire.ErrorReply("not_found", str(e))))
        except ValueError as e:  # a robot id in the key that is not one
            query.reply_err(wire.encode(wire.ErrorReply("bad_request", str(e))))
        except Exception as e:
            log.exception("adapter listing failed")
            query.reply_err(wire.encode(wire.ErrorReply("internal", f"listing failed: {type(e).__name__}")))
