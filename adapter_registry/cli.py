"""`fleet registry ...`: query and manage the adapter registry.

Every command takes ``--db URL`` (default $FLEET_REGISTRY_URL, else sqlite:///fleet-data/registry.db),
``--artifacts DIR`` and ``--json`` (data on stdout as one JSON document, messages on stderr).
Exit codes: 0 ok, 1 failure, 2 usage / bad input, 3 not found (robot, version, alias, job),
4 corrupt or missing artifact, 5 conflict (e.g. nothing to roll back to).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from adapter_registry import DEFAULT_URL
from adapter_registry.errors import EXIT_FAILURE, InvalidInput, RegistryError, UnknownAlias, UnknownRobot
from adapter_registry.store import parse_ref
from perception_common.safe_text import printable

__all__ = ["register", "main"]

EXAMPLES = """examples:
  fleet registry robots list --page 2 --page-size 100 --json
  fleet registry versions list robot-7
  fleet registry show robot-7            # the robot, its aliases and its champion
  fleet registry show robot-7/3          # version 3
  fleet registry show robot-7@champion --json
  fleet registry promote robot-7/4 --reason "better mAP on held-out split"
  fleet registry rollback robot-7 --reason "false positives in the corridor"
  fleet registry history robot-7 --json
  fleet registry diff robot-7/3 robot-7/4
  fleet registry gc --keep-last 5 --dry-run
"""


def _common() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("registry options")
    g.add_argument("--db", metavar="URL", default=None,
                   help="registry database URL (sqlite:///PATH or postgresql://...); default $FLEET_REGISTRY_URL "
                        f"or {DEFAULT_URL}")
    g.add_argument("--artifacts", metavar="DIR", default=None,
                   help="artifact directory; default $FLEET_ARTIFACT_ROOT or artifacts/ beside the SQLite file")
    g.add_argument("--json", action="store_true", help="print data as JSON on stdout (messages go to stderr)")
    return p


def _paging(p: argparse.ArgumentParser) -> None:
    p.add_argument("--page", type=int, default=1, help="1-based page number (default 1)")
    p.add_argument("--page-size", type=int, default=50, help="items per page, 1..1000 (default 50)")


def register(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EXAMPLES
    common = _common()
    sub = parser.add_subparsers(dest="verb", metavar="VERB")

    def verb(name: str, help_text: str, func: Callable[..., int], parent=sub) -> argparse.ArgumentParser:
        p = parent.add_parser(name, help=help_text, description=help_text, parents=[common])
        p.set_defaults(func=lambda args: _run(args, func))
        return p

    robots = sub.add_parser("robots", help="robots").add_subparsers(dest="robots_verb", metavar="VERB")
    p = verb("list", "list robots (sorted by id)", _robots_list, robots)
    p.add_argument("--environment", default=None, help="only robots in this environment")
    _paging(p)

    versions = sub.add_parser("versions", help="adapter versions").add_subparsers(dest="versions_verb", metavar="VERB")
    p = verb("list", "list a robot's adapter versions, newest first", _versions_list, versions)
    p.add_argument("robot")
    _paging(p)

    p = verb("show", "show a robot (ROBOT), a version (ROBOT/N) or an alias's version (ROBOT@ALIAS)", _show)
    p.add_argument("ref")

    p = verb("promote", "point an alias (default champion) at ROBOT/N (or at ROBOT@OTHER's version)", _promote)
    p.add_argument("ref")
    p.add_argument("--alias", default="champion")
    p.add_argument("--reason", default="", help="why (kept in the alias history)")

    p = verb("rollback", "move an alias (default champion) back to its previous version", _rollback)
    p.add_argument("robot")
    p.add_argument("--alias", default="champion")
    p.add_argument("--reason", default="", help="why (kept in the alias history)")

    p = verb("history", "alias history of a robot, oldest first", _history)
    p.add_argument("robot")
    p.add_argument("--alias", default=None, help="only this alias (default: all)")

    p = verb("diff", "compare two versions' metrics and configs (B - A)", _diff)
    p.add_argument("a")
    p.add_argument("b")

    p = verb("gc", "delete old versions (never an aliased one) and unreferenced artifacts", _gc)
    p.add_argument("--keep-last", type=int, default=5, help="newest versions kept per robot (default 5)")
    p.add_argument("--dry-run", action="store_true", help="only report what would be deleted")
    p.add_argument("--artifact-grace", type=float, default=3600.0, metavar="SECONDS",
                   help="keep unreferenced artifacts younger than this (default 3600)")

    p = verb("verify", "read a version's artifact and check its sha256 (exit 4 if corrupt)", _verify)
    p.add_argument("ref")
    p.add_argument("--output", "-o", default=None, help="also write the verified artifact to this file")

    p = verb("register", "register an adapter version from a safetensors file", _register)
    p.add_argument("robot")
    p.add_argument("artifact", help="safetensors file")
    p.add_argument("--metrics", required=True, help="JSON object or @FILE: {tasknet: {...}, adapted: {...}}")
    p.add_argument("--config", default="{}", help="JSON object or @FILE: the training config")
    p.add_argument("--dataset-fingerprint", default=None)
    p.add_argument("--parent", type=int, default=None, help="parent version number")
    p.add_argument("--environment", default=None, help="create the robot in this environment if it is new")
    p.add_argument("--promote", action="store_true", help="also make the new version champion")

    jobs = sub.add_parser("jobs", help="adaptation jobs").add_subparsers(dest="jobs_verb", metavar="VERB")
    p = verb("list", "list jobs, newest first", _jobs_list, jobs)
    p.add_argument("--robot", default=None)
    p.add_argument("--state", default=None, choices=["queued", "running", "succeeded", "failed", "cancelled"])
    _paging(p)
    p = verb("show", "show one job", _jobs_show, jobs)
    p.add_argument("job_id", type=int)
    p = verb("cancel", "cancel a queued or running job", _jobs_cancel, jobs)
    p.add_argument("job_id", type=int)
    p.add_argument("--reason", default="")

    verb("migrate", "create or upgrade the registry schema to the newest migration", _migrate)


# -- plumbing ---------------------------------------------------------------------------------
def _run(args: argparse.Namespace, func: Callable[..., int]) -> int:
    from sqlalchemy.exc import SQLAlchemyError


    try:
        from adapter_registry.opening import open_store

        store = open_store(args.db, args.artifacts)
    except (RegistryError, SQLAlchemyError, ValueError, OSError) as exc:
        return _error(args, exc, getattr(exc, "exit_code", EXIT_FAILURE))
    try:
        return func(store, args)
    except RegistryError as exc:
        return _error(args, exc, exc.exit_code)
    except (SQLAlchemyError, OSError) as exc:
        return _error(args, exc, EXIT_FAILURE)
    finally:
        store.close()


def _error(args: argparse.Namespace, exc: BaseException, code: int) -> int:
    msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    _say(f"fleet registry: error: {msg}", file=sys.stderr)
    if getattr(args, "json", False):
        _emit({"error": {"type": type(exc).__name__, "message": msg, "exit_code": code}})
    return code


def _emit(data: Any) -> None:
    json.dump(data, sys.stdout, indent=2, sort_keys=False, default=str)
    sys.stdout.write("\n")


def _say(text: Any = "", file: Any = None) -> None:
    """``print`` for every line shown to people: robot-chosen strings (an environment, tags, a
    job's error) are escaped, so they cannot drive the operator's terminal
    (perception_common/safe_text.py). JSON output (``_emit``) escapes them itself."""
    print(printable(text), file=file or sys.stdout)


def _log(msg: str) -> None:
    _say(msg, file=sys.stderr)


def _table(rows: list[list[Any]], header: list[str]) -> None:
    cells = [header] + [["-" if c is None else printable(c) for c in r] for r in rows]  # escaped before aligned
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    for r in cells:
        _say("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())


def _json_arg(text: str, what: str) -> dict:
    try:
        raw = Path(text[1:]).read_text() if text.startswith("@") else text
        value = json.loads(raw)
    except (OSError, json.JSONDecodeError) as exc:
        raise InvalidInput(f"--{what}: not a JSON object or readable @FILE ({exc})") from None
    if not isinstance(value, dict):
        raise InvalidInput(f"--{what}: must be a JSON object")
    return value


def _metric(v: Any, section: str, key: str = "map") -> str:
    x = (v.metrics.get(section) or {}).get(key) if isinstance(v.metrics.get(section), dict) else None
    return f"{x:.4f}" if isinstance(x, (int, float)) else "-"


def _page_footer(page: Any, what: str) -> None:
    _log(f"page {page.page}/{page.pages} ({page.total} {what})")


def _print_page(args: argparse.Namespace, page: Any, what: str, header: list[str], row: Any) -> int:
    """A page as JSON (``--json``) or as a table of ``row(item)``; its footer on stderr."""
    if args.json:
        _emit(page.to_dict())
    else:
        _table([row(item) for item in page.items], header)
    _page_footer(page, what)
    return 0


def _print_event(args: argparse.Namespace, event: Any, text: str) -> int:
    if args.json:
        _emit(event.to_dict())
    else:
        _log(text)
    return 0


def _print_version(v: Any) -> None:
    d = v.to_dict()
    for k in ("robot_id", "version", "aliases", "parent_version", "created", "dataset_fingerprint",
              "artifact_sha256", "artifact_size", "artifact_uri"):
        _say(f"{k:20} {d[k] if d[k] not in (None, []) else '-'}")
    for kind in ("tasknet", "r2snet"):
        b = d[kind]
        text = "-" if b is None else "{} {} (id {}, sha256 {})".format(b["name"], b["version"], b["id"], b["sha256"] or "-")
        _say(f"{kind:20} {text}")
    _say(f"{'kind':20} {(d['config'] or {}).get('kind') or '-'}")
    _print_detectors(v)
    _say(f"{'metrics':20} {json.dumps(d['metrics'], sort_keys=True)}")
    _say(f"{'config':20} {json.dumps(d['config'], sort_keys=True)}")


def _print_detectors(v: Any) -> None:
    """The held-out figures of the three detectors and the gate's decision, where recorded."""
    for side, label in (("tasknet", "TaskNet @0.75"), ("recalibrated", "recalibrated"), ("adapted", "adapter")):
        m = v.metrics.get(side)
        if isinstance(m, dict) and "map_full" in m:
            f = lambda k, m=m: "-" if m.get(k) is None else f"{m[k]:.1f}"  # noqa: E731
            _say(f"{label:20} full mAP {f('map_full')} [{f('map_full_lo')}, {f('map_full_hi')}]  at {f('threshold')}: "
                  f"TP {f('tp')} FP {f('fp')} BFD {f('bfd')}")
    gate = v.metrics.get("gate")
    if isinstance(gate, dict):
        _say(f"{'gate':20} {gate.get('reason')} (registered: {gate.get('register')}, champion: {gate.get('promote')})")
        for r in gate.get("reasons") or []:
            _say(f"{'':20} - {r}")
        _print_gate_curve(gate)


def _print_gate_curve(gate: dict) -> None:
    """The operating-curve figures the gate recorded (fleet/services/gate.py), where it did."""
    figures = gate.get("figures") or {}
    f = lambda v, sign="": "-" if not isinstance(v, (int, float)) else f"{v:{sign}.1f}"  # noqa: E731
    for side in ("adapter", "fallback", "champion"):
        m = figures.get(side)
        if isinstance(m, dict) and "tp_at_bfd" in m:
            label = figures.get("fallback_name") if side == "fallback" else side
            _say(f"{'curve':20} {label}: TP@BFD {f(m.get('tp_at_bfd'))} [{f(m.get('tp_at_bfd_lo'))}, "
                  f"{f(m.get('tp_at_bfd_hi'))}], door AP {f(m.get('door_ap'))}, full-curve mAP {f(m.get('map_full'))}")
    d = (figures.get("adapter_vs_fallback") or {}).get("tp_at_bfd")
    if isinstance(d, dict):
        _say(f"{'curve':20} adapter - fallback: TP@BFD {f(d.get('diff'), '+')} [{f(d.get('lo'), '+')}, {f(d.get('hi'), '+')}]")
    trusted = figures.get("trusted")
    trusted = trusted if isinstance(trusted, dict) else {}
    best = trusted.get("best_ever")
    if isinstance(best, dict):  # what the candidates were judged against on the trusted frames
        former = ", ".join(f"v{c.get('version')} {f(c.get('tp_at_bfd'))}" for c in trusted.get("former") or []
                           if isinstance(c, dict))
        _say(f"{'trusted':20} {trusted.get('n_images')} frames: against the champion v{(trusted.get('champion') or {}).get('version')}"
             f" and the best-ever champion v{best.get('version')}{' (the champion)' if best.get('current') else ''}: "
             f"TP@BFD {f(best.get('tp_at_bfd'))}; former champions re-judged (TP@BFD): {former or '-'}")


def _print_datasets(datasets: list[Any]) -> None:
    """The datasets a version was trained on (adapter_registry/datasets.py), oldest first."""
    for d in datasets:
        boxes = ", ".join(f"{k} {v}" for k, v in sorted(d.boxes_per_class.items())) or "no boxes"
        trust = f", trusted since v{d.trusted_version}" if d.trusted_version is not None else ""
        parent = f"parent {d.parent_id}" if d.parent_id is not None else "first"
        print(f"{'dataset':20} {d.id} ({parent}): {d.fingerprint[:12]}, {d.n_images} images ({boxes}), "
              f"{d.n_heldout} held out{trust}, {d.created.isoformat()}")
    if not datasets:
        print(f"{'dataset':20} - (none recorded)")


# -- verbs ------------------------------------------------------------------------------------
def _robots_list(store: Any, args: argparse.Namespace) -> int:
    page = store.list_robots(args.page, args.page_size, environment=args.environment)
    return _print_page(args, page, "robots", ["ROBOT", "ENVIRONMENT", "VERSIONS", "TAGS", "CREATED"],
                       lambda r: [r.id, r.environment, r.last_version, json.dumps(r.tags, sort_keys=True),
                                  r.created.isoformat()])


def _versions_list(store: Any, args: argparse.Namespace) -> int:
    page = store.list_versions(args.robot, args.page, args.page_size)
    return _print_page(args, page, "versions", ["VERSION", "ALIASES", "PARENT", "TASKNET_MAP", "ADAPTED_MAP", "SHA256", "CREATED"],
                       lambda v: [v.version, ",".join(v.aliases) or None, v.parent_version, _metric(v, "tasknet"),
                                  _metric(v, "adapted"), v.artifact_sha256[:12], v.created.isoformat()])


def _show(store: Any, args: argparse.Namespace) -> int:
    if "/" in args.ref or "@" in args.ref:
        v = store.resolve(args.ref)
        datasets = store.datasets.of_version(v.robot_id, v.version)
        if args.json:
            _emit({**v.to_dict(), "datasets": [d.to_dict() for d in datasets]})
        else:
            _print_version(v)
            _print_datasets(datasets)
        return 0
    robot = store.get_robot(parse_ref(args.ref).robot_id)
    aliases = store.list_aliases(robot.id)
    try:
        champion = store.get_alias(robot.id, "champion")
    except UnknownAlias:
        champion = None
    versions = store.list_versions(robot.id, 1, 1)
    if args.json:
        _emit({"robot": robot.to_dict(), "aliases": aliases, "version_count": versions.total,
               "latest_version": versions.items[0].version if versions.items else None,
               "champion": champion.to_dict() if champion else None})
        return 0
    _say(f"{'robot':20} {robot.id}")
    _say(f"{'environment':20} {robot.environment or '-'}")
    _say(f"{'tags':20} {json.dumps(robot.tags, sort_keys=True)}")
    _say(f"{'created':20} {robot.created.isoformat()}")
    _say(f"{'versions':20} {versions.total} stored, latest {versions.items[0].version if versions.items else '-'}")
    _say(f"{'aliases':20} {', '.join(f'{k}={v}' for k, v in aliases.items()) or '-'}")
    if champion:
        _say(f"{'champion':20} {champion.ref} ({(champion.config or {}).get('kind') or 'r2snet'}): full-curve mAP "
              f"adapter {_metric(champion, 'adapted', 'map_full')}, recalibrated TaskNet "
              f"{_metric(champion, 'recalibrated', 'map_full')}, TaskNet {_metric(champion, 'tasknet', 'map_full')}")
        gate = champion.metrics.get("gate")
        if isinstance(gate, dict):
            _say(f"{'why':20} {gate.get('reason')}")
            _print_gate_curve(gate)
    latest = versions.items[0] if versions.items else None
    refused = (latest.metrics.get("gate") or {}) if latest is not None and "champion" not in latest.aliases else {}
    if latest is not None and isinstance(refused, dict) and refused.get("promote") is False:  # refused
        print(f"{'latest':20} {latest.ref} not promoted: {refused.get('reason')}")
    return 0


def _event_rows(events: list[Any]) -> list[list[Any]]:
    return [[e.id, e.alias, e.action, e.from_version, e.to_version, e.created.isoformat(), e.reason or None]
            for e in events]


_EVENT_HEADER = ["ID", "ALIAS", "ACTION", "FROM", "TO", "WHEN", "REASON"]


def _promote(store: Any, args: argparse.Namespace) -> int:
    ref = parse_ref(args.ref)
    if ref.version is None and ("@" not in args.ref):
        raise InvalidInput("promote needs ROBOT/N (or ROBOT@ALIAS), not a bare robot id")
    version = ref.version if ref.version is not None else store.resolve(args.ref).version
    event = store.set_alias(ref.robot_id, args.alias, version, args.reason)
    return _print_event(args, event, f"{ref.robot_id}@{args.alias}: {event.from_version or '-'} -> {event.to_version}")


def _rollback(store: Any, args: argparse.Namespace) -> int:
    event = store.rollback(args.robot, args.alias, args.reason)
    return _print_event(args, event, f"{args.robot}@{args.alias}: rolled back {event.from_version} -> {event.to_version}")


def _history(store: Any, args: argparse.Namespace) -> int:
    events = store.alias_history(args.robot, args.alias)
    if args.json:
        _emit([e.to_dict() for e in events])
    else:
        _table(_event_rows(events), _EVENT_HEADER)
    return 0


def _diff(store: Any, args: argparse.Namespace) -> int:
    d = store.diff(args.a, args.b)
    if args.json:
        _emit(d.to_dict())
        return 0
    _say(f"A = {d.a}, B = {d.b}; same artifact: {d.same_artifact}; same base models: {d.same_base_models}")

    def fmt(x: Any) -> str:
        return f"{x:.4f}" if isinstance(x, float) else ("-" if x is None else str(x))

    _table([[m.name, fmt(m.a), fmt(m.b), "-" if m.delta is None else f"{m.delta:+.4f}"] for m in d.metrics],
           ["METRIC", "A", "B", "B-A"])
    if d.config_changes:
        _say("config changes:")
        _table([[k, json.dumps(a), json.dumps(b)] for k, (a, b) in d.config_changes.items()], ["KEY", "A", "B"])
    return 0


def _gc(store: Any, args: argparse.Namespace) -> int:
    report = store.gc(keep_last=args.keep_last, dry_run=args.dry_run, artifact_grace_s=args.artifact_grace)
    if args.json:
        _emit(report.to_dict())
    else:
        verb = "would delete" if report.dry_run else "deleted"
        _log(f"{verb} {len(report.deleted_versions)} versions; kept {report.kept_aliased} older versions that "
             f"aliases or rollbacks need; {report.deleted_artifacts} artifacts ({report.freed_bytes} bytes) freed")
        for ref in report.deleted_versions:
            _say(ref)
    return 0


def _verify(store: Any, args: argparse.Namespace) -> int:
    v = store.resolve(args.ref)
    data = store.read_artifact(v)  # raises ArtifactCorruptError -> exit 4
    if args.output:
        out = Path(args.output)
        fd, tmp = tempfile.mkstemp(dir=out.parent if str(out.parent) else ".", suffix=".part")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    result = {"ref": v.ref, "sha256": v.artifact_sha256, "size": len(data), "ok": True, "output": args.output}
    _emit(result) if args.json else _log(f"{v.ref}: artifact {v.artifact_sha256} ok ({len(data)} bytes)")
    return 0


def _register(store: Any, args: argparse.Namespace) -> int:
    metrics, config = _json_arg(args.metrics, "metrics"), _json_arg(args.config, "config")
    try:
        store.get_robot(args.robot)
    except UnknownRobot:
        if args.environment is None:
            raise
        store.ensure_robot(args.robot, args.environment)
    v = store.register_version(args.robot, args.artifact, metrics=metrics, config=config,
                               dataset_fingerprint=args.dataset_fingerprint, parent_version=args.parent)
    if args.promote:
        store.set_alias(args.robot, "champion", v.version, "registered with --promote")
        v = store.get_version(args.robot, v.version)
    _emit(v.to_dict()) if args.json else _log(f"registered {v.ref} (artifact {v.artifact_sha256})")
    return 0


def _jobs_list(store: Any, args: argparse.Namespace) -> int:
    page = store.jobs.list(args.robot, args.state, args.page, args.page_size)
    return _print_page(args, page, "jobs", ["JOB", "ROBOT", "STATE", "ATTEMPTS", "PROGRESS", "WORKER", "MESSAGE", "ERROR"],
                       lambda j: [j.id, j.robot_id, j.state, j.attempts, f"{j.progress:.2f}", j.worker_id, j.message,
                                  j.error])


def _jobs_show(store: Any, args: argparse.Namespace) -> int:
    j = store.jobs.get(args.job_id)
    if args.json:
        _emit(j.to_dict())
    else:
        for k, v in j.to_dict().items():
            _say(f"{k:14} {json.dumps(v) if isinstance(v, (dict, list)) else ('-' if v is None else v)}")
    return 0


def _jobs_cancel(store: Any, args: argparse.Namespace) -> int:
    j = store.jobs.cancel(args.job_id, args.reason)
    _emit(j.to_dict()) if args.json else _log(f"job {j.id}: {j.state}")
    return 0


def _migrate(store: Any, args: argparse.Namespace) -> int:
    from adapter_registry import db

    rev = db.current_revision(store.engine)  # open_store already upgraded to the newest revision
    _emit({"revision": rev, "head": db.HEAD_REVISION, "url": store.engine.url.render_as_string(hide_password=True)}) \
        if args.json else _log(f"registry schema at revision {rev}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m adapter_registry.cli ...` (same as `fleet registry ...`)."""
    parser = argparse.ArgumentParser(prog="fleet registry")
    register(parser)
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
