"""Adapter registry at fleet scale, side by side with MLflow's model-registry store.

Fixture: --robots robots x --versions versions each (default 10,000 x 20 = 200,000 versions),
bulk-inserted straight into the tables (the same shape for both stores: one registered model
per robot, every version, alias ``champion`` on one version per robot). Then, through each
store's public API: champion lookup, registering a new version, list pages, database size.

    .venv/bin/python benchmarks/bench_registry.py                    # full size, with MLflow if installed
    .venv/bin/python benchmarks/bench_registry.py --robots 500 --versions 5 --no-mlflow
    .venv/bin/python benchmarks/bench_registry.py --db postgresql://postgres@127.0.0.1:54329/fleet_test

MLflow is optional (`pip install -e ".[bench]"`); without it only this registry is measured.
Registration timings include writing and fsync-ing the artifact (this registry) and SQLite's
fsync on commit (both stores use SQLite with synchronous=FULL, MLflow's default).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import random
import shutil
import statistics
import sys
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

from sqlalchemy import insert

from adapter_registry.models import AdapterVersionRow, AliasHistoryRow, AliasRow, RobotRow
from adapter_registry.opening import open_store

CHUNK = 5000


def timed(fn, n: int) -> list[float]:
    """Milliseconds of each of n calls of fn(i)."""
    out = []
    for i in range(n):
        t = time.perf_counter()
        fn(i)
        out.append((time.perf_counter() - t) * 1000)
    return out


def summary(ms: list[float]) -> dict:
    ms = sorted(ms)
    return {"median_ms": statistics.median(ms), "p95_ms": ms[int(0.95 * (len(ms) - 1))], "n": len(ms)}


def tiny_safetensors(seed: int) -> bytes:
    header = {"w": {"dtype": "F32", "shape": [64], "data_offsets": [0, 256]}, "__metadata__": {"seed": str(seed)}}
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    return len(raw).to_bytes(8, "little") + raw + random.Random(seed).randbytes(256)


def metrics_for(rng: random.Random) -> dict:
    def entry() -> dict:
        m = round(rng.uniform(0.3, 0.9), 4)
        return {"map": m, "map_full": round(m * 0.9, 4), "tp": rng.randint(50, 200), "fp": rng.randint(0, 40),
                "bfd": rng.randint(0, 10)}

    return {"tasknet": entry(), "adapted": entry()}


CONFIG = {"lr": 0.001, "epochs": 30, "batch_size": 16, "proposals_k": 100, "seed": 0}


def _all_versions(names: list[str], versions: int):
    """(robot, version, a fake artifact sha256) for every version of the fixture."""
    for r in names:
        for n in range(1, versions + 1):
            yield r, n, hashlib.sha256(f"{r}/{n}".encode()).hexdigest()


def fill_and_sample(fill, store, robots: int, versions: int, champions: dict[str, int], lookups: int):
    """Fill ``store`` with ``fill`` -> (fill seconds, robot names, the rng, ``lookups`` robots to
    look up), the same sample for both stores."""
    t = time.perf_counter()
    fill(store, robots, versions, champions)
    fill_s = time.perf_counter() - t
    names = list(champions)
    rng = random.Random(2)
    return fill_s, names, rng, [rng.choice(names) for _ in range(lookups)]


def insert_in_chunks(conn, table, rows) -> None:
    """Bulk INSERT of ``rows`` (dicts) into an ORM ``table``, CHUNK rows per statement."""
    batch = []
    for row in rows:
        batch.append(row)
        if len(batch) >= CHUNK:
            conn.execute(insert(table), batch)
            batch = []
    if batch:
        conn.execute(insert(table), batch)


# -- this registry --------------------------------------------------------------------------------------
def fill_ours(store, robots: int, versions: int, champions: dict[str, int]) -> None:
    rng = random.Random(1)
    t0 = datetime(2026, 1, 1, tzinfo=UTC)
    tn = store.ensure_base_model("tasknet", "tasknet-builtin", "1", "0" * 64)
    r2 = store.ensure_base_model("r2snet", "r2snet-pretrained", "1", "1" * 64)
    with store.engine.begin() as conn:
        names = list(champions)
        for k in range(0, robots, CHUNK):
            conn.execute(insert(RobotRow), [{"id": r, "environment": f"env-{i % 8}", "tags": {"site": f"s{i % 50}"},
                                             "created": t0, "last_version": versions}
                                            for i, r in enumerate(names[k:k + CHUNK], start=k)])
        def version_rows():
            for r, n, sha in _all_versions(names, versions):
                yield {"robot_id": r, "version": n, "parent_version": n - 1 or None, "tasknet_id": tn.id,
                       "r2snet_id": r2.id, "dataset_fingerprint": sha[:16], "config": CONFIG,
                       "metrics": metrics_for(rng), "artifact_sha256": sha, "artifact_size": 1_200_000,
                       "artifact_uri": f"file:///artifacts/sha256/{sha[:2]}/{sha}.safetensors",
                       "created": t0 + timedelta(minutes=n)}

        insert_in_chunks(conn, AdapterVersionRow, version_rows())
        for k in range(0, robots, CHUNK):
            chunk = names[k:k + CHUNK]
            conn.execute(insert(AliasRow), [{"robot_id": r, "name": "champion", "version": champions[r],
                                             "updated": t0} for r in chunk])
            conn.execute(insert(AliasHistoryRow), [{"robot_id": r, "alias": "champion", "from_version": None,
                                                    "to_version": champions[r], "action": "set",
                                                    "reason": "bench fixture", "created": t0} for r in chunk])


def bench_ours(url: str, workdir: Path, robots: int, versions: int, lookups: int, registrations: int,
               champions: dict[str, int]) -> dict:
    store = open_store(url, workdir / "artifacts")
    try:
        fill_s, names, rng, sample = fill_and_sample(fill_ours, store, robots, versions, champions, lookups)
        for r in sample[:50]:  # warm the pool and statement caches
            store.get_alias(r)
        champ = timed(lambda i: store.get_alias(sample[i], "champion"), lookups)
        wrong = [i for i in range(0, lookups, 97) if store.get_alias(sample[i]).version != champions[sample[i]]]
        assert not wrong, "champion lookup returned a wrong version"
        by_ref = timed(lambda i: store.resolve(f"{sample[i]}/{1 + i % versions}"), lookups)
        reg_robots = [rng.choice(names) for _ in range(registrations)]
        metrics = metrics_for(rng)
        reg = timed(lambda i: store.register_version(reg_robots[i], tiny_safetensors(i), metrics=metrics,
                                                     config=CONFIG, dataset_fingerprint="bench"), registrations)
        deep = max(1, robots // 100)  # a page deep in the list (page 1 for a small fixture)
        pages = {
            "robots page 1 (50)": summary(timed(lambda i: store.list_robots(1, 50), 50)),
            f"robots page {deep} (50)": summary(timed(lambda i: store.list_robots(deep, 50), 50)),
            "versions of a robot, page 1 (20)": summary(timed(lambda i: store.list_versions(sample[i], 1, 20), 50)),
        }
        if store.engine.dialect.name == "sqlite":
            with store.engine.connect() as conn:
                conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
        return {"fill_s": fill_s, "champion": summary(champ), "resolve_version": summary(by_ref),
                "register": summary(reg), "pages": pages, "db_bytes": store.database_size_bytes()}
    finally:
        store.close()


# -- MLflow -------------------------------------------------------------------------------------------
def fill_mlflow(store, robots: int, versions: int, champions: dict[str, int]) -> None:
    # lazy: mlflow is the optional [bench] extra (main checks that it is installed)
    from mlflow.store.model_registry.dbmodels.models import SqlModelVersion, SqlRegisteredModel, SqlRegisteredModelAlias

    rng = random.Random(1)
    t0 = int(datetime(2026, 1, 1, tzinfo=UTC).timestamp() * 1000)
    names = list(champions)
    with store.engine.begin() as conn:
        for k in range(0, robots, CHUNK):
            conn.execute(insert(SqlRegisteredModel), [{"name": r, "creation_time": t0, "last_updated_time": t0}
                                                      for r in names[k:k + CHUNK]])
        def version_rows():
            for r, n, sha in _all_versions(names, versions):
                # MLflow keeps metrics on runs, not versions; the description carries the same JSON
                # so both databases hold comparable data.
                yield {"name": r, "version": n, "creation_time": t0 + n * 60000, "last_updated_time": t0,
                       "description": json.dumps({"metrics": metrics_for(rng), "config": CONFIG}),
                       "current_stage": "None", "source": f"file:///artifacts/{sha}",
                       "storage_location": f"file:///artifacts/{sha}", "status": "READY"}

        insert_in_chunks(conn, SqlModelVersion, version_rows())
        for k in range(0, robots, CHUNK):
            conn.execute(insert(SqlRegisteredModelAlias), [{"name": r, "alias": "champion", "version": champions[r]}
                                                           for r in names[k:k + CHUNK]])


def bench_mlflow(workdir: Path, robots: int, versions: int, lookups: int, registrations: int,
                 champions: dict[str, int]) -> dict:
    # lazy: mlflow is the optional [bench] extra (main checks that it is installed)
    from mlflow.store.model_registry.sqlalchemy_store import SqlAlchemyStore

    path = workdir / "mlflow.db"
    t = time.perf_counter()
    store = SqlAlchemyStore(f"sqlite:///{path}")
    init_s = time.perf_counter() - t
    fill_s, names, rng, sample = fill_and_sample(fill_mlflow, store, robots, versions, champions, lookups)
    for r in sample[:50]:
        store.get_model_version_by_alias(r, "champion")
    champ = timed(lambda i: store.get_model_version_by_alias(sample[i], "champion"), lookups)
    wrong = [i for i in range(0, lookups, 97)
             if int(store.get_model_version_by_alias(sample[i], "champion").version) != champions[sample[i]]]
    assert not wrong, "MLflow champion lookup returned a wrong version"
    by_ref = timed(lambda i: store.get_model_version(sample[i], 1 + i % versions), lookups)
    reg_robots = [rng.choice(names) for _ in range(registrations)]
    reg = timed(lambda i: store.create_model_version(reg_robots[i], f"file:///artifacts/new-{i}"), registrations)
    token_state: dict[str, str | None] = {}

    def second_page(i: int) -> None:
        first = store.search_registered_models(max_results=50)
        token_state["t"] = first.token
        store.search_registered_models(max_results=50, page_token=first.token)

    pages = {
        "robots page 1 (50)": summary(timed(lambda i: store.search_registered_models(max_results=50), 20)),
        "robots page 1 + page 2 (50 each)": summary(timed(second_page, 10)),
        "versions of a robot, page 1 (20)": summary(timed(
            lambda i: store.search_model_versions(f"name = '{sample[i]}'", max_results=20), 50)),
    }
    store.engine.dispose()
    return {"init_s": init_s, "fill_s": fill_s, "champion": summary(champ), "resolve_version": summary(by_ref),
            "register": summary(reg), "pages": pages, "db_bytes": path.stat().st_size}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, default=10_000)
    ap.add_argument("--versions", type=int, default=20, help="versions per robot")
    ap.add_argument("--lookups", type=int, default=2000, help="champion lookups timed")
    ap.add_argument("--registrations", type=int, default=200, help="registrations timed")
    ap.add_argument("--db", default=None, help="this registry's URL (default: a SQLite file in a temp dir); "
                                               "PostgreSQL: use an empty database")
    ap.add_argument("--no-mlflow", action="store_true", help="skip the MLflow side")
    ap.add_argument("--workdir", default=None, help="where the databases go (default: a temp dir, removed)")
    ap.add_argument("--json", action="store_true", help="also print all figures as JSON")
    args = ap.parse_args(argv)
    logging.disable(logging.WARNING)  # MLflow / Alembic chatter

    workdir = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="bench_registry_"))
    workdir.mkdir(parents=True, exist_ok=True)
    rng = random.Random(0)
    champions = {f"robot-{i:05d}": rng.randint(max(1, args.versions - 5), args.versions) for i in range(args.robots)}
    url = args.db or f"sqlite:///{workdir}/registry.db"
    print(f"fixture: {args.robots} robots x {args.versions} versions = {args.robots * args.versions} versions; "
          f"{args.lookups} lookups, {args.registrations} registrations; workdir {workdir}", file=sys.stderr)
    results: dict = {"robots": args.robots, "versions_per_robot": args.versions}
    try:
        results["ours"] = bench_ours(url, workdir, args.robots, args.versions, args.lookups, args.registrations,
                                     champions)
        print(f"adapter_registry: fixture loaded in {results['ours']['fill_s']:.1f} s", file=sys.stderr)
        if args.no_mlflow:
            results["mlflow"] = "skipped (--no-mlflow)"
        else:
            try:  # lazy: mlflow is the optional [bench] extra
                import mlflow

                results["mlflow_version"] = mlflow.__version__
            except ImportError:
                results["mlflow"] = "not installed (pip install -e '.[bench]')"
            else:
                results["mlflow"] = bench_mlflow(workdir, args.robots, args.versions, args.lookups,
                                                 args.registrations, champions)
                print(f"mlflow: schema created in {results['mlflow']['init_s']:.1f} s, fixture loaded in "
                      f"{results['mlflow']['fill_s']:.1f} s", file=sys.stderr)
    finally:
        if not args.workdir:
            shutil.rmtree(workdir, ignore_errors=True)
    report(results, url)
    if args.json:
        print(json.dumps(results, indent=2))
    return 0


def report(results: dict, url: str) -> None:
    ours, ml = results["ours"], results["mlflow"]
    have_ml = isinstance(ml, dict)
    backend = url.split(":", 1)[0]
    print(f"\nadapter registry benchmark: {results['robots']} robots x {results['versions_per_robot']} versions "
          f"(this registry on {backend}; MLflow {results.get('mlflow_version', '')} on sqlite)")
    rows = [("champion lookup", "champion"), ("get version ROBOT/N", "resolve_version"),
            ("register a version", "register")]
    print(f"{'operation':40} {'ours median':>12} {'ours p95':>10} {'mlflow median':>14} {'mlflow p95':>11} "
          f"{'speed-up':>9}")
    for label, key in rows:
        o = ours[key]
        line = f"{label:40} {o['median_ms']:>10.3f}ms {o['p95_ms']:>8.3f}ms"
        if have_ml:
            m = ml[key]
            line += f" {m['median_ms']:>12.3f}ms {m['p95_ms']:>9.3f}ms {m['median_ms'] / o['median_ms']:>8.1f}x"
        print(line)
    for label, o in ours["pages"].items():
        line = f"{label:40} {o['median_ms']:>10.3f}ms {o['p95_ms']:>8.3f}ms"
        if have_ml and label in ml["pages"]:
            m = ml["pages"][label]
            line += f" {m['median_ms']:>12.3f}ms {m['p95_ms']:>9.3f}ms {m['median_ms'] / o['median_ms']:>8.1f}x"
        print(line)
    if have_ml:
        for label, m in ml["pages"].items():
            if label not in ours["pages"]:
                print(f"{'(mlflow) ' + label:40} {'':>12} {'':>10} {m['median_ms']:>12.3f}ms {m['p95_ms']:>9.3f}ms")
    line = f"{'database size':40} {ours['db_bytes'] / 2**20:>10.1f}MB"
    if have_ml:
        line += f" {'':>10} {ml['db_bytes'] / 2**20:>12.1f}MB"
    print(line)
    if not have_ml:
        print(f"MLflow: {ml}")
    target = ours["champion"]["median_ms"] <= 2.0 and (not have_ml or
                                                       ml["champion"]["median_ms"] >= 10 * ours["champion"]["median_ms"])
    print(f"target (champion lookup <= 2 ms{' and >= 10x faster than MLflow' if have_ml else ''}): "
          f"{'met' if target else 'NOT met'}")


if __name__ == "__main__":
    raise SystemExit(main())
