"""The netns test's world: Linux network namespaces joined by veth links that this module
creates and removes, with the fleet's processes started inside them.

    building b1 --198.18.1.0/24--+
    building b2 --198.18.2.0/24--+-- cloud (router, TaskNet responder, orchestrator, PostgreSQL)
    workers     --198.18.3.0/24--+

Addresses come only from 198.18.0.0/15 (reserved for benchmark networks), on veth links whose
both ends are created directly inside the namespaces: no host interface is touched, no
namespace gets a default route or any route beyond its own links, so nothing can leave. Names
carry this process's pid, so two runs never collide; ``close`` stops every process, PostgreSQL
and deletes the namespaces (their veths go with them), also after a failure.

Every process is a `python -m fleet ...` under the project's supervisor, prefixed with
``ip netns exec NS``. Each namespace is a host: its robots keep their adapter caches in their
own folder, and nothing but the registry database (PostgreSQL over the workers' link) is shared
by the orchestrator and the workers (artifact_root "registry": docs/deployment.md).
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from fleet.security.credentials import identity_folder, init_fleet, issue
from fleet.services.supervisor import ROOT, Child, Supervisor
from perception_common.runtime import child_processes

LINKS = {"b1": 1, "b2": 2, "workers": 3}  # namespace -> third octet of its link to the cloud
PORT = 7447
PG_PORT = 5432
LEASE_MS = 3000  # mesh routers: a dead link is noticed within about this long (docs/deployment.md)
FAST_ADAPTATION = {"epochs": 1, "flip": False, "threads": 1, "proposal_batch": 4}
ENVIRONMENT = "e1_dark_corridor"
PG_PASSWORD = "netns-test-only"


def cloud_ip(ns: str) -> str:
    return f"198.18.{LINKS[ns]}.1"


def peer_ip(ns: str) -> str:
    return f"198.18.{LINKS[ns]}.2"


def unavailable() -> str | None:
    """Why this machine cannot run the test (None: it can)."""
    if os.geteuid() != 0:
        return "needs root (Linux network namespaces); CI runs as root"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"fmprobe{os.getpid()}"
    r = child_processes.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` failed: {r.stderr.strip()}"
    child_processes.run(["ip", "netns", "del", probe], capture_output=True)
    if pg_bin() is None:
        return "no PostgreSQL server binaries (/usr/lib/postgresql/*/bin; .ci/postgres.sh installs them)"
    return None


def pg_bin() -> Path | None:
    env = os.environ.get("FLEET_PG_BIN")
    candidates = [Path(env)] if env else sorted(Path("/usr/lib/postgresql").glob("*/bin"), key=lambda p: p.parent.name)
    for c in reversed(candidates):
        if (c / "initdb").is_file() and (c / "pg_ctl").is_file():
            return c
    return None


def _ip(*args: str) -> None:
    child_processes.run(["ip", *args], check=True, capture_output=True, text=True, timeout=20)


class Mesh:
    def __init__(self, out: Path):
        self.out = Path(out)
        tag = str(os.getpid())
        self.ns = {name: f"fm{tag}-{name}" for name in ("cloud", *LINKS)}
        self.veth = {name: (f"fm{tag}c{n}", f"fm{tag}p{n}") for name, n in LINKS.items()}  # <= 15 characters
        self.sup = Supervisor(self.out / "logs", env={**os.environ, "PGPASSWORD": PG_PASSWORD,
                                                      "R2SNET_PRETRAINED": str(ROOT / "weights" / "r2snet_pretrained.safetensors")})
        self.creds = self.out / "credentials"
        self.pg_dir: Path | None = None
        self._created: list[str] = []

    # -- network ---------------------------------------------------------------------------------
    def build_network(self) -> None:
        for name in self.ns.values():
            _ip("netns", "add", name)
            self._created.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        for name, (cloud_end, peer_end) in self.veth.items():
            _ip("link", "add", cloud_end, "netns", self.ns["cloud"], "type", "veth", "peer", "name", peer_end,
                "netns", self.ns[name])
            _ip("-n", self.ns["cloud"], "addr", "add", f"{cloud_ip(name)}/24", "dev", cloud_end)
            _ip("-n", self.ns[name], "addr", "add", f"{peer_ip(name)}/24", "dev", peer_end)
            _ip("-n", self.ns["cloud"], "link", "set", cloud_end, "up")
            _ip("-n", self.ns[name], "link", "set", peer_end, "up")

    def routes(self, name: str) -> str:
        return child_processes.run(["ip", "-n", self.ns[name], "route", "show"], capture_output=True, text=True,
                                   timeout=10).stdout

    def set_link(self, name: str, up: bool) -> None:
        """The building end of ``name``'s link to the cloud, down or up (`ip link set`)."""
        _ip("-n", self.ns[name], "link", "set", self.veth[name][1], "up" if up else "down")

    def exec_prefix(self, name: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[name]]

    # -- credentials -----------------------------------------------------------------------------
    def issue_credentials(self, robots: dict[str, list[str]]) -> None:
        init_fleet(self.creds)
        issue(self.creds, "router", "cloud", hosts=tuple(cloud_ip(n) for n in LINKS))
        for b in robots:
            issue(self.creds, "router", b)
            issue(self.creds, "observer", b)
            for r in robots[b]:
                issue(self.creds, "robot", r)
        for role, ident in [("orchestrator", "main"), ("responder", "t1"), ("worker", "w1"), ("worker", "w2")]:
            issue(self.creds, role, ident)

    def identity(self, role: str, ident: str) -> str:
        return str(identity_folder(self.creds, role, ident))

    # -- PostgreSQL in the cloud namespace -------------------------------------------------------
    def start_postgres(self) -> None:
        """initdb (password authentication) and start it on the cloud's loopback and its
        workers' link, inside the cloud namespace."""
        bin_dir = pg_bin()
        assert bin_dir is not None
        self.pg_dir = Path(tempfile.mkdtemp(prefix="fleet-netns-pg-"))
        child_processes.run(["chown", "postgres", str(self.pg_dir)], check=True)
        (self.pg_dir / "pw").write_text(PG_PASSWORD + "\n")
        child_processes.run(["chown", "postgres", str(self.pg_dir / "pw")], check=True)
        as_pg = ["runuser", "-u", "postgres", "--"]
        child_processes.run([*as_pg, str(bin_dir / "initdb"), "-D", str(self.pg_dir / "data"), "-U", "postgres",
                             f"--pwfile={self.pg_dir / 'pw'}", "-A", "scram-sha-256", "-E", "UTF8", "--no-locale"],
                            check=True, capture_output=True, timeout=120)
        with open(self.pg_dir / "data" / "pg_hba.conf", "a") as f:
            f.write(f"host all all {peer_ip('workers')}/32 scram-sha-256\n")
        opts = (f"-c listen_addresses=127.0.0.1,{cloud_ip('workers')} -p {PG_PORT} -k {self.pg_dir} "
                "-c fsync=off -c max_connections=100")
        child_processes.run([*self.exec_prefix("cloud"), *as_pg, str(bin_dir / "pg_ctl"), "-D", str(self.pg_dir / "data"),
                             "-l", str(self.pg_dir / "server.log"), "-w", "-t", "60", "-o", opts, "start"],
                            check=True, capture_output=True, timeout=90)
        child_processes.run([*self.exec_prefix("cloud"), str(bin_dir / "psql"), "-h", "127.0.0.1", "-p", str(PG_PORT),
                             "-U", "postgres", "-d", "postgres", "-qc", "CREATE DATABASE fleet"],
                            check=True, capture_output=True, timeout=30, env={**os.environ, "PGPASSWORD": PG_PASSWORD})

    def pg_url(self, host: str) -> str:
        return f"postgresql://postgres@{host}:{PG_PORT}/fleet"  # the password comes from PGPASSWORD

    def stop_postgres(self) -> None:
        bin_dir = pg_bin()
        if self.pg_dir is None or bin_dir is None:
            return
        child_processes.run(["runuser", "-u", "postgres", "--", str(bin_dir / "pg_ctl"), "-D", str(self.pg_dir / "data"),
                             "-m", "immediate", "-w", "-t", "30", "stop"], capture_output=True, timeout=60)
        shutil.rmtree(self.pg_dir, ignore_errors=True)
        self.pg_dir = None

    # -- fleet processes -------------------------------------------------------------------------
    def start(self, ns: str, name: str, args: list[str], ready: str, timeout_s: float = 120.0,
              module: str = "fleet") -> Child:
        child = self.sup.start(name, args, module=module, prefix=self.exec_prefix(ns))
        if ready:
            self.sup.wait_for_line(child, ready, timeout_s)
        return child

    def start_cloud(self) -> None:
        listen = ["--listen", f"tls/127.0.0.1:{PORT}"]
        for n in LINKS:
            listen += ["--listen", f"tls/{cloud_ip(n)}:{PORT}"]
        self.start("cloud", "router-cloud", ["router", *listen, "--lease-ms", str(LEASE_MS), "--credentials", str(self.creds),
                                                         "--identity", "cloud"],
                   "listening", 30)
        local = f"tls/127.0.0.1:{PORT}"
        self.start("cloud", "tasknet", ["--router", local, "--weights", str(ROOT / "weights" / "tasknet_general.safetensors"),
                                        "--responder-id", "t1", "--workers", "1", "--torch-threads", "1",
                                        "--credentials", self.identity("responder", "t1")], "serving", module="cloud_tasknet")
        self.start("cloud", "orchestrator", ["orchestrator", "--router", local, "--registry-url", self.pg_url("127.0.0.1"),
                                             "--artifact-root", "registry", "--upload-root", str(self.out / "cloud" / "uploads"),
                                             "--min-samples", "8", "--status-poll-s", "0.5",
                                             "--adaptation", json.dumps(FAST_ADAPTATION),
                                             "--credentials", self.identity("orchestrator", "main")], "orchestrator ready")

    def start_building(self, b: str) -> None:
        self.start(b, f"router-{b}", ["router", "--listen", f"tls/127.0.0.1:{PORT}", "--connect", f"tls/{cloud_ip(b)}:{PORT}",
                                      "--lease-ms", str(LEASE_MS), "--credentials", str(self.creds), "--identity", b], "listening", 30)
        self.start(b, f"observer-{b}", ["--router", f"tls/127.0.0.1:{PORT}", "--credentials", self.identity("observer", b),
                                        "--out", str(self.observed(b))], "observing", 60, module="tests.netns.observe")

    def observed(self, b: str) -> Path:
        return self.out / f"observed-{b}.jsonl"

    def start_worker(self, w: str) -> Child:
        # the gate is not under test here: every version becomes champion (--gate always); nor is
        # the signed ONNX (tests/test_agent_champion.py): without its export (tens of CPU-seconds
        # per version) the job made during the outage fits the outage, and robots run on torch
        return self.start("workers", w, ["worker", "--router", f"tls/{cloud_ip('workers')}:{PORT}",
                                         "--registry-url", self.pg_url(cloud_ip("workers")), "--artifact-root", "registry",
                                         "--worker-id", w, "--lease-seconds", "20", "--heartbeat-s", "2", "--poll-s", "0.5",
                                         "--torch-threads", "1", "--gate", "always", "--no-export-onnx",
                                         "--credentials", self.identity("worker", w)], "ready")

    def start_robot(self, b: str, robot: str, seed: int, fps: float) -> Child:
        return self.start(b, robot, ["agent", "--robot", robot, "--router", f"tls/127.0.0.1:{PORT}", "--source", "sim",
                                     "--environment", ENVIRONMENT, "--seed", str(100_000 + seed * 1000), "--fps", str(fps),
                                     "--onboard", "sim:12", "--onboard-seed", str(seed), "--k", "30",
                                     "--tasknet-timeout-s", "3", "--cache-dir", str(self.out / b / "agents"),
                                     "--credentials", self.identity("robot", robot)], "running on", 240)

    def cloud_ops(self, *args: str) -> str:
        r = child_processes.run([*self.exec_prefix("cloud"), os.sys.executable, "-m", "tests.netns.cloud_ops", *args],
                                cwd=ROOT, env=self.sup.env, capture_output=True, text=True, timeout=60)
        if r.returncode != 0:
            raise RuntimeError(f"cloud_ops {args} failed: {r.stderr[-2000:]}")
        return r.stdout.strip()

    # -- observations ----------------------------------------------------------------------------
    def rows(self, b: str, kind: str) -> list[dict]:
        try:
            lines = self.observed(b).read_text().splitlines()
        except FileNotFoundError:
            return []
        out = []
        for line in lines:
            try:
                row = json.loads(line)
            except json.JSONDecodeError:  # a line being written
                continue
            if row["kind"] == kind:
                out.append(row)
        return out

    def close(self) -> None:
        try:
            self.sup.stop_all(20.0)
        finally:
            try:
                self.stop_postgres()
            finally:
                for name in reversed(self._created):
                    child_processes.run(["ip", "netns", "del", name], capture_output=True, timeout=20)
                self._created.clear()


def wait(cond, timeout_s: float, what: str, poll_s: float = 0.25):
    """``cond``'s first truthy value within ``timeout_s`` (bounded), else AssertionError."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f}s waiting for {what}")
        time.sleep(poll_s)
