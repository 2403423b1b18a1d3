"""`fleet demo`: the whole simulated fleet on loopback, end to end, in one command.

1. starts (each `python -m fleet ...`, one process group, logs in ``out_dir/logs``): a Zenoh
   router on a free port, a TaskNet responder, the orchestrator and ``workers`` adaptation
   workers, sharing a fresh SQLite registry in ``out_dir``;
2. starts, at once with the services, ``robots`` robot agents (default 4, one per target
   environment), each onboarding with ``onboard_samples`` frames rendered from its environment
   (``holdout`` of them held out for the gate) as soon as the orchestrator is up, then running
   its simulated camera; the worker adapts each robot, the gate decides (fleet/services/gate.py), the robot
   fetches and hot-swaps its champion, then evaluates ``eval_frames`` frames it never
   uploaded with the TaskNet at 0.75, its recalibrated TaskNet and its adapter;
3. prints progress (job status from Zenoh), then per robot: environment, version, which
   detector it runs and why, the three detectors' full-curve mAP and TP / FP / BFD at their
   operating points, and the timings (``--json``: one JSON document on
   stdout, progress on stderr), and writes ``out_dir/report/index.html``.

With ``rounds`` 2 or more, each later round (fleet/demo/rounds.py): every robot runs
``record_frames`` frames of its operation with its champion and records them (``fleet agent
--record DIR``); ``select_frames`` of them are chosen (``select_strategy``), exported with the
robot's detections as pre-labels, labelled by the simulated labeller (the simulator's truth) and
read back; the robot uploads them again (a second onboarding: a new job, a new version that
must pass the gate) and evaluates the same unseen frames as in round 1, so the report shows
each round's gain.

Every process is stopped at the end, on error and on Ctrl-C (``fleet.services.supervisor``).

Secure by default (``secure``): the demo creates a fresh fleet CA in ``out_dir/credentials``,
issues one identity per process (router, orchestrator, responder, workers, robots and the
demo's own observer session), and every process joins over mutual TLS on a
``tls/127.0.0.1`` port, under the router's generated access control; workers sign every
adapter and robots install only signed, registry-listed ones (docs/security.md).
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from fleet.demo.rounds import RoundPlan, label_round, round_gains
from fleet.labelling.selection import STRATEGIES
from fleet.security.credentials import identity_folder, init_fleet, issue
from fleet.services.supervisor import Supervisor
from fleet.sim.environment import TARGET_ENVIRONMENTS, load_environment
from perception_common.config import check_types, require, require_valid, setting
from perception_common.runtime import child_processes
from perception_common.transport.keys import check_id
from perception_common.transport.zenoh_config import free_loopback_port, open_client
from perception_common.upload_caps import DEFAULT_MAX_UPLOAD_SAMPLES
from perception_common.weights_path import default_pretrained_path, resolve_weights

__all__ = ["DemoConfig", "demo_credentials", "DETECTORS", "FIGURES", "robot_result", "print_table",
           "run_demo"]


@dataclass
class DemoConfig:
    robots: int = setting(4, "simulated robots, each a `fleet agent` process")
    environments: list = setting(factory=list, help_text="environment names or JSON files, one per robot, cycled ([]: the target environments)")
    # 175 at 0.43: the gate judges 75 held-out frames, as 300 at the adaptation's 0.25 did, and the
    # adapter trains on a pool of 100, the size the yardstick measured to keep the full pool's
    # TP@BFD gain (docs/results.md, the image branch from randomised buildings): each job about
    # half the CPU of a pool of 225
    onboard_samples: int = setting(175, "labelled frames each robot uploads (holdout of them held out for the gate, the rest its pool)")
    holdout: float = setting(0.43, "share of each upload held out for the gate (the jobs' AdaptationConfig.holdout, "
                                   "unless adaptation sets it); the rest is the pool the adapter trains on")
    eval_frames: int = setting(40, "unseen frames each robot evaluates with its final adapter")
    tasknet_weights: str = setting("weights/tasknet_general.safetensors", "TaskNet safetensors the responder serves ('random:SEED' = untrained)")
    r2snet_weights: str = setting("", 'pre-trained R2SNet; "" = weights/r2snet_pretrained.safetensors ($R2SNET_PRETRAINED)')
    # two: a job is single-threaded, and with one worker the jobs ran one after the other while a core idled
    workers: int = setting(2, "adaptation workers (`fleet worker` processes)")
    worker_torch_threads: int = setting(1, "torch threads of each worker; see AdaptationConfig.threads")
    adaptation: dict = setting(factory=dict, help_text="AdaptationConfig overrides for every job ({}: the anchored adapter with its image branch, r2snet/adaptation.py)")
    # False: the mirrored pass over the pool's images was ~8 of a job's ~35 CPU-s (BFNet features
    # and the anchored head's rows); the image branch still mirrors its crops (image_branch's flip)
    flip_features: bool = setting(False, "mirrored copies of the pool's images for the anchored head (AdaptationConfig.flip, "
                                         "unless adaptation sets it)")
    # 2 folds over epochs 0 / 5 / 10, not 3 over 0 / 5 / 10 / 15: the branch's cross-validation was
    # most of a job's CPU, and this cut each job from ~54 to ~35 CPU-s; the gate still judges every
    # adapter on the robot's held-out frames, so a weaker choice shows as a fallback, not a false gain.
    # Only the branch with its door output is a candidate (besides none): the class-only candidates
    # were a second training per fold, and on the demo's four pools the door output won the
    # cross-validation every time (docs/results.md, "The fast tier, the demo and duplicates, round five")
    image_branch: dict = setting(factory=lambda: {"folds": 2, "epoch_grid": [0], "door_epoch_grid": [0, 5, 10], "flip": True},
                                 help_text="ImageBranchTrainConfig overrides for every job (AdaptationConfig.image_branch, "
                                           "unless adaptation sets it; {}: the adaptation's own cross-validation)")
    min_samples: int = setting(10, "the orchestrator refuses uploads with fewer labelled samples")
    k: int = setting(30, "TaskNet proposals per frame")
    out_dir: str = setting("fleet-data/demo", "the demo's registry, artifacts, logs and report (emptied first)")
    timeout_s: float = setting(900.0, "the whole demo; processes are stopped when it runs out")
    examples: int = setting(3, "example frames per robot in the report")
    # 0.2: a waiting frame costs ~40 ms of CPU (render, JPEG, TaskNet) and is never evaluated;
    # at 0.5 fps four robots took ~4 % of the two cores from the workers
    waiting_fps: float = setting(0.2, "camera pace of a robot waiting for its adapter (CPU left to the worker)")
    # 0: the demo shows no drift signal, and the reference's TaskNet queries (one per onboarding
    # frame, ~20 ms of the responder's CPU each) came when the first jobs ask for their proposals
    drift_pool_frames: int = setting(0, "onboarding frames each robot asks the TaskNet for, as its drift reference "
                                        "(fleet agent --drift-pool-frames; 0: no drift signal)")
    report: bool = setting(True, "write the HTML report under <out_dir>/report")
    robot_prefix: str = setting("robot", "robot ids are <robot_prefix>1, <robot_prefix>2, ...")
    secure: bool = setting(True, "mutual TLS + access control + signed adapters (--no-secure: plain TCP, for debugging)")
    rounds: int = setting(1, "1: onboard and adapt once; 2+: then record, select, label (simulated) and upload again, per round")
    record_frames: int = setting(150, "later rounds: frames of operation each robot records (what the frames are selected from)")
    select_frames: int = setting(60, "later rounds: recorded frames selected, labelled and uploaded")
    select_strategy: str = setting("uncertainty", "later rounds: how the frames are selected (fleet samples select)", choices=STRATEGIES)

    def __post_init__(self) -> None:
        check_types(self)
        for name in ("robots", "onboard_samples", "workers", "worker_torch_threads", "min_samples", "k", "rounds",
                     "record_frames", "select_frames"):
            require(self, name, getattr(self, name) >= 1, "must be >= 1")
        for name in ("eval_frames", "examples", "drift_pool_frames"):
            require(self, name, getattr(self, name) >= 0, "must be >= 0")
        for name in ("timeout_s", "waiting_fps"):
            require(self, name, getattr(self, name) > 0, "must be > 0")
        require(self, "holdout", 0.0 < self.holdout < 1.0, "must lie in (0, 1)")
        require(self, "environments", all(isinstance(e, str) and e for e in self.environments), "must be a list of names or files")
        require_valid(self, "robot_prefix", lambda v: check_id(f"{v}1", "robot id"))
        require(self, "select_frames", self.select_frames <= self.record_frames, "must be at most record_frames")
        require(self, "select_frames", self.rounds == 1 or self.select_frames >= self.min_samples,
                "must be at least min_samples (a later round uploads the selected frames only)")


def _log(msg: str, as_json: bool) -> None:
    print(msg, file=sys.stderr if as_json else sys.stdout, flush=True)


def _fresh(out: Path) -> None:
    """The demo's own data only (registry, artifacts, uploads, caches, logs, report)."""
    for name in ("registry.db", "registry.db-wal", "registry.db-shm"):
        (out / name).unlink(missing_ok=True)
    for name in ("artifacts", "uploads", "agents", "logs", "robots", "report", "credentials", "recordings", "labelling",
                 "onnx-templates"):
        shutil.rmtree(out / name, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)


def demo_credentials(root: Path, robots: list[str], workers: int) -> dict[str, str]:
    """A fresh fleet CA under ``root`` and one identity per demo process -> {process name:
    identity folder}; "router" maps to the credentials root itself (the router's flag)."""
    init_fleet(root)
    out = {"router": str(root)}
    for name, role, ident in ([("router-id", "router", "main"), ("orchestrator", "orchestrator", "main"),
                               ("tasknet", "responder", "tasknet-0"), ("demo", "observer", "demo")]
                              + [(f"worker{w + 1}", "worker", f"worker{w + 1}") for w in range(workers)]
                              + [(r, "robot", r) for r in robots]):
        issue(root, role, ident)
        if name != "router-id":
            out[name] = str(identity_folder(root, role, ident))
    return out


def _wait_presence(session: Any, key: str, timeout_s: float, sup, watch: set[str]) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if list(session.liveliness().get(key, timeout=2.0)):
            return
        for c in sup.dead(watch):
            raise RuntimeError(f"{c.name} exited with {c.proc.returncode}:\n{c.tail()}")
        time.sleep(0.2)
    raise TimeoutError(f"nothing announced {key} within {timeout_s:.0f}s")


DETECTORS = (("tasknet", "TaskNet @0.75"), ("recalibrated", "recalibrated TaskNet"), ("adapted", "adapted"))
FIGURES = ("map_full", "map_full_lo", "map_full_hi", "map", "tp", "fp", "bfd", "threshold", "tp_at_bfd", "tp_at_bfd_lo",
           "tp_at_bfd_hi", "curve", "door_ap", "class_accuracy")


def robot_result(summary: dict, job: dict | None) -> dict:
    """One robot's line of the demo's results, from its agent report and its final job status:
    the three detectors on frames it never uploaded, which one it runs and why."""
    m = summary.get("metrics") or {}
    pick = lambda d: None if d is None else {k: d.get(k) for k in FIGURES}  # noqa: E731
    ev = {e["event"]: e for e in summary.get("events", [])}
    t_onb = ev.get("onboarded", {}).get("t")
    t_inst = ev.get("adapter_installed", {}).get("t")
    job_metrics = (job or {}).get("metrics") or {}
    return {
        "robot_id": summary["robot_id"], "environment": summary.get("environment"),
        "adapter_version": summary.get("adapter_version"),
        "runs": summary.get("adapter_kind") or job_metrics.get("kind") if summary.get("adapter_version") else "tasknet",
        "gate": None if job is None else job.get("outcome"),
        "gate_reason": None if job is None else job.get("message"),
        "gate_reasons": (job_metrics.get("gate") or {}).get("reasons", []),
        "eval_frames": m.get("frames", 0),
        **{name: pick(m.get(name)) for name, _ in DETECTORS},
        "heldout_at_adaptation": None if job is None else job.get("metrics"),
        "timings": {
            "upload_s": ev.get("onboarded", {}).get("upload_s"),
            "adaptation_s": None if job is None else job.get("seconds"),
            "onboarding_to_champion_s": None if t_onb is None or t_inst is None else round(t_inst - t_onb + ev["onboarded"].get("upload_s", 0), 3),
            "adapter_fetch_s": ev.get("adapter_ready", {}).get("fetch_s"),
            "frame_ms_median": summary.get("frame_ms_median"),
        },
        "agent_rss_mb": summary.get("rss_mb"),
        "frames": summary.get("frames"),
        "examples": summary.get("examples", []),
    }


def print_table(results: dict) -> None:
    print(f"\nfleet demo: {len(results['robots'])} robots in {results['wall_s']:.1f}s "
          f"(router {results['router']})")
    cols = "".join(f" | {label[:20]:>20} {'TP':>5} {'FP':>5} {'BFD':>5}" for _, label in DETECTORS)
    head = f"{'robot':10} {'environment':20} {'ver':>3} {'runs':22}{cols} | {'frames':>6} {'adapt s':>7}"
    print(head)
    print("-" * len(head))
    f = lambda d, k: "-" if not d or d.get(k) is None else f"{d[k]:.1f}"  # noqa: E731
    for r in results["robots"]:
        cells = "".join(f" | {f(r.get(n), 'map_full'):>20} {f(r.get(n), 'tp'):>5} {f(r.get(n), 'fp'):>5} {f(r.get(n), 'bfd'):>5}"
                        for n, _ in DETECTORS)
        print(f"{r['robot_id']:10} {str(r['environment']):20} {str(r['adapter_version'] or '-'):>3} {str(r.get('runs') or '-'):22}"
              f"{cells} | {r['eval_frames']:>6} {(r['timings']['adaptation_s'] or 0):7.1f}")
        if any((r.get(n) or {}).get("tp_at_bfd") is not None for n, _ in DETECTORS):
            print(f"{'':10} TP@BFD: " + ", ".join(f"{label} {f(r.get(n), 'tp_at_bfd')}" for n, label in DETECTORS))
        if r.get("gate_reason"):
            print(f"{'':10} why: {r['gate_reason']}")
    print("Full-curve mAP (VOC AP@0.5 x100 after NMS) on frames each robot never uploaded; TP / FP / BFD in % of "
          "ground-truth doors at each detector's operating threshold (TaskNet 0.75; the others chosen on the robot's pool).")
    for line in _round_lines(results.get("round_gains", [])):
        print(line)
    if results.get("report"):
        print(f"report: {results['report']}")


def _round_lines(gains: list[dict]) -> list[str]:
    """Each robot's rounds: what it runs and its TP@BFD and full-curve mAP, with the gain over the round before."""
    num = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
    gain = lambda v: "" if v is None else f" ({v:+.1f})"  # noqa: E731
    lines = ["Per round (what each robot runs, on the same unseen frames):"] if gains else []
    for g in gains:
        lines.append(f"  round {g['round']} {g['robot_id']:10} v{g['version'] or '-'} {str(g['runs'] or '-'):22} "
                     f"gate {str(g['gate'] or '-'):9} TP@BFD {num(g['tp_at_bfd'])}{gain(g['gain_tp_at_bfd'])}  "
                     f"full mAP {num(g['map_full'])}{gain(g['gain_map_full'])}")
    return lines


class _BadConfig(Exception):
    """A demo setting that cannot work (exit code 2); the message says which and why."""


def _check_inputs(config: DemoConfig) -> tuple[list[str], Path]:
    """(the environments, the pre-trained R2SNet) of ``config``, or _BadConfig."""
    envs = list(config.environments) or list(TARGET_ENVIRONMENTS)
    try:
        for e in envs:
            load_environment(e)
    except Exception as e:
        raise _BadConfig(str(e)) from e
    weights = config.tasknet_weights
    if not weights.startswith("random") and not resolve_weights(weights).is_file():
        raise _BadConfig(f"TaskNet weights not found: {weights} (train them with `fleet tasknet train`, "
                         f"or pass --tasknet-weights)")
    # found, not loaded: the demo process itself never imports torch (~3 CPU-s, tests/test_demo_config.py)
    r2s = Path(config.r2snet_weights) if config.r2snet_weights else default_pretrained_path()
    if not r2s.is_file():
        raise _BadConfig(f"pre-trained R2SNet not found: {r2s} (run `fleet r2snet pretrain`, or pass --r2snet-weights)")
    if config.rounds > 1 and not agent_records():
        raise _BadConfig("--rounds 2 records each robot's operation with `fleet agent --record DIR`, which this "
                         "agent does not offer")
    return envs, r2s


def agent_records() -> bool:
    """Whether `fleet agent` takes ``--record DIR`` (the later rounds need it)."""
    p = child_processes.run([sys.executable, "-m", "fleet", "agent", "--help"], capture_output=True, text=True, timeout=120)
    return p.returncode == 0 and "--record " in p.stdout


@dataclass
class _Plan:
    """One demo run: what it starts, with which flags, where it writes, and when it began."""
    config: DemoConfig
    as_json: bool
    t_start: float
    r2s: Path
    out: Path
    robots: list[tuple[str, str]]  # (robot id, environment)
    router: str
    creds: dict[str, str]  # process name -> identity folder ({}: plain TCP)

    @classmethod
    def fresh(cls, config: DemoConfig, as_json: bool, t_start: float, envs: list[str], r2s: Path) -> _Plan:
        """A plan on a fresh ``out_dir`` (the demo's own data removed), with new credentials."""
        out = Path(config.out_dir).resolve()
        _fresh(out)
        robots = [(f"{config.robot_prefix}{i + 1}", envs[i % len(envs)]) for i in range(config.robots)]
        router = f"{'tls' if config.secure else 'tcp'}/127.0.0.1:{free_loopback_port()}"
        creds = demo_credentials(out / "credentials", [r for r, _ in robots], config.workers) if config.secure else {}
        return cls(config, as_json, t_start, r2s, out, robots, router, creds)

    @property
    def registry(self) -> str:
        return f"sqlite:///{self.out / 'registry.db'}"

    @property
    def common(self) -> list[str]:
        return ["--router", self.router]

    @property
    def store_args(self) -> list[str]:
        return ["--registry-url", self.registry, "--artifact-root", str(self.out / "artifacts")]

    def report_path(self, robot: str, round_no: int) -> Path:
        """The agent report of ``robot`` after round ``round_no`` (round 1: <robot>.json)."""
        return self.out / "robots" / (f"{robot}.json" if round_no == 1 else f"{robot}.round{round_no}.json")

    def cred(self, name: str) -> list[str]:
        return ["--credentials", self.creds[name]] if self.creds else []

    def elapsed(self) -> float:
        return time.monotonic() - self.t_start

    def log(self, msg: str) -> None:
        """``msg`` with the seconds since the demo began."""
        _log(f"[{self.elapsed():6.1f}s] {msg}", self.as_json)


class _JobWatch:
    """The robots' job status as the demo's observer session receives it (on Zenoh's callback
    thread): the latest state of each robot's job, and a progress line when it changes."""

    def __init__(self, plan: _Plan):
        self.plan = plan
        self.jobs: dict[str, dict] = {}
        self._last_print: dict[str, float] = {}

    def on_status(self, sample: Any) -> None:
        from perception_common.transport import wire

        try:
            st = wire.decode(sample.payload.to_bytes(), wire.JobStatus)
        except wire.WireError:
            return
        prev = self.jobs.get(st.robot_id, {})
        if prev.get("state") in ("succeeded", "failed") and st.state != prev.get("state") and st.job_id == prev.get("job_id"):
            return  # a late progress message after the end
        d = asdict(st)
        if st.state == "succeeded" and "seconds" not in d:
            d["seconds"] = None
        self.jobs[st.robot_id] = {**prev, **{k: v for k, v in d.items() if v is not None}}
        now = time.monotonic()
        if st.state != prev.get("state") or now - self._last_print.get(st.robot_id, 0) > 5:
            self._last_print[st.robot_id] = now
            extra = f" -> v{st.version} {st.outcome}" if st.state == "succeeded" else ""
            extra += f" error: {st.error}" if st.error else ""
            self.plan.log(f"job {st.job_id} {st.robot_id}: {st.state} {st.progress * 100:3.0f}% {st.message[:60]}{extra}")


@contextlib.contextmanager
def _signals_end_demo():
    """SIGTERM ends the demo like Ctrl-C does: through run_demo's finally-blocks."""
    def _on_term(*_):
        raise KeyboardInterrupt

    prev = {}
    if threading.current_thread() is threading.main_thread():
        # SIGINT explicitly too: a demo started in the background of a script inherits SIGINT
        # ignored, and Python then never raises KeyboardInterrupt on Ctrl-C / kill -INT.
        for sig in (signal.SIGINT, signal.SIGTERM):
            prev[sig] = signal.signal(sig, _on_term)
    try:
        yield
    finally:
        for sig, handler in prev.items():
            signal.signal(sig, handler)


def _start_services(plan: _Plan, sup: Supervisor) -> set[str]:
    """The TaskNet responder, the orchestrator and the workers -> their process names."""
    config = plan.config
    # `python -m cloud_tasknet` is `fleet tasknet serve` without the training CLI's imports.
    sup.start("tasknet", [*plan.common, "--weights", config.tasknet_weights, "--responder-id", "tasknet-0",
                          # two dispatchers: the first jobs' proposals (2 x 175 frames) came while a core idled
                          "--workers", "2", "--torch-threads", "1", *plan.cred("tasknet")], module="cloud_tasknet")
    orch_args = ["orchestrator", *plan.common, *plan.store_args, "--upload-root", str(plan.out / "uploads"),
                 "--min-samples", str(config.min_samples), *plan.cred("orchestrator")]
    if config.onboard_samples > DEFAULT_MAX_UPLOAD_SAMPLES:  # the demo's own robots: let their uploads in
        orch_args += ["--max-upload-samples", str(config.onboard_samples)]
    orch_args += ["--adaptation", json.dumps({"holdout": config.holdout, "flip": config.flip_features,
                                               "image_branch": config.image_branch, **config.adaptation})]
    sup.start("orchestrator", orch_args)
    for w in range(config.workers):
        sup.start(f"worker{w + 1}", ["worker", *plan.common, *plan.store_args, "--worker-id", f"worker{w + 1}",
                                     "--torch-threads", str(config.worker_torch_threads),
                                     # one trace of the adapters' graph for the demo, not one per worker
                                     "--onnx-templates", str(plan.out / "onnx-templates"),
                                     *plan.cred(f"worker{w + 1}")])
    return {"router", "tasknet", "orchestrator"} | {f"worker{w + 1}" for w in range(config.workers)}


def _agent(plan: _Plan, sup: Supervisor, name: str, rid: str, env: str, report: Path, args: list[str]):
    """One `fleet agent` process for robot ``rid`` on its simulated camera, as ``name``."""
    return sup.start(name, ["agent", "--robot", rid, *plan.common, "--source", "sim", "--environment", env,
                            "--k", str(plan.config.k), "--cache-dir", str(plan.out / "agents"), "--report", str(report),
                            *args, *plan.cred(rid)])


def _eval_seed(i: int) -> int:
    """The first frame seed of robot i's unseen evaluation frames (the same in every round)."""
    return 1_000_000 + 10_000 * i


def _evaluating(plan: _Plan, i: int, onboard: str) -> list[str]:
    """An agent's flags for one round: upload ``onboard``, wait for the job's champion, evaluate."""
    config = plan.config
    return ["--seed", str(_eval_seed(i)), "--onboard", onboard, "--frames", str(config.eval_frames),
            "--wait-champion-s", str(config.timeout_s), "--waiting-fps", str(config.waiting_fps),
            "--examples", str(config.examples), "--drift-pool-frames", str(config.drift_pool_frames),
            "--orchestrator-wait-s", str(config.timeout_s)]  # started with the services (_run_fleet)


def _start_robots(plan: _Plan, sup: Supervisor) -> dict:
    """One `fleet agent` per robot: onboarding, waiting for its champion, then evaluating."""
    agents = {}
    for i, (rid, env) in enumerate(plan.robots):
        agents[rid] = _agent(plan, sup, rid, rid, env, plan.report_path(rid, 1),
                             [*_evaluating(plan, i, f"sim:{plan.config.onboard_samples}"), "--onboard-seed", str(10_000 * i)])
        plan.log(f"{rid} started ({env})")
    return agents


def _failed(agents: dict) -> dict:
    return {rid: c for rid, c in agents.items() if c.proc.returncode not in (0, None)}


def _later_round(plan: _Plan, sup: Supervisor, infra: set[str], round_no: int) -> tuple[bool, dict, dict]:
    """Round ``round_no`` >= 2: every robot records its operation with its champion, the frames
    are selected and labelled (fleet/demo/rounds.py), and every robot uploads them and
    evaluates again -> (timed out, {robot: what the labelling did}, the round's agents)."""
    config = plan.config
    recording = {rid: plan.out / "recordings" / f"{rid}.round{round_no}" for rid, _ in plan.robots}
    recorders = {rid: _agent(plan, sup, f"{rid}-record{round_no}", rid, env, plan.out / "robots" / f"{rid}.record{round_no}.json",
                             ["--seed", str(_eval_seed(i) + 1_000_000 * round_no), "--frames", str(config.record_frames),
                              "--record", str(recording[rid])])
                 for i, (rid, env) in enumerate(plan.robots)}
    plan.log(f"round {round_no}: {len(recorders)} robots recording {config.record_frames} frames of operation each")
    if _wait_for_robots(plan, sup, recorders, infra):
        return True, {}, {}
    for c in _failed(recorders).values():
        raise RuntimeError(f"{c.name} exited with {c.proc.returncode}:\n{c.tail()}")
    labelling, agents = {}, {}
    for i, (rid, env) in enumerate(plan.robots):
        done = label_round(recording[rid], plan.out / "labelling" / f"{rid}.round{round_no}",
                           RoundPlan(env, config.select_frames, config.select_strategy))
        labelling[rid] = done
        plan.log(f"{rid}: {done['selected']} of {done['recorded']} recorded frames selected ({done['strategy']}), "
                 f"the simulated labeller changed {done['corrections']} boxes ({done['prelabels']} pre-labels, "
                 f"{done['true_doors']} true doors); "
                 f"uploading {done['uploaded']} frames")
        agents[rid] = _agent(plan, sup, f"{rid}-round{round_no}", rid, env, plan.report_path(rid, round_no),
                             _evaluating(plan, i, done["upload"]))
    return _wait_for_robots(plan, sup, agents, infra), labelling, agents


def _wait_for_robots(plan: _Plan, sup: Supervisor, agents: dict, infra: set[str]) -> bool:
    """Until every robot has exited -> whether the demo's time ran out first (the robots are
    then stopped). A service that dies on the way is an error."""
    deadline = plan.t_start + plan.config.timeout_s
    while any(c.proc.poll() is None for c in agents.values()):
        dead = sup.dead(infra)
        if dead:
            raise RuntimeError(f"{dead[0].name} exited with {dead[0].proc.returncode}:\n{dead[0].tail()}")
        if time.monotonic() > deadline:
            # Stop the robots gracefully: each writes its report with what it has.
            plan.log(f"timeout ({plan.config.timeout_s:.0f}s): stopping the robots")
            for c in agents.values():
                sup.stop(c, 20.0)
            return True
        time.sleep(0.5)
    return False


def _run_fleet(plan: _Plan, watch: _JobWatch, phases: dict, rounds: list[dict]) -> tuple[bool, dict]:
    """Start the router, the services and the robots, wait for the robots (every round: each
    one's jobs and labelling appended to ``rounds``), stop everything -> (timed out, the robots
    that failed: {robot id: process})."""

    from perception_common.transport import keys

    sup = Supervisor(plan.out / "logs", env={**os.environ, "R2SNET_PRETRAINED": str(plan.r2s.resolve())})
    with sup:
        r = sup.start("router", ["router", "--listen", plan.router, *plan.cred("router")])
        sup.wait_for_line(r, "listening", 30)
        plan.log(f"router on {plan.router}")
        with open_client(plan.router, credentials=plan.creds.get("demo")) as session:
            sub = session.declare_subscriber("fleet/robot/*/job/status", watch.on_status)
            infra = _start_services(plan, sup)
            # the robots at once: they render their onboarding frames while the services import
            # torch, and each waits for the orchestrator before it uploads (--orchestrator-wait-s)
            agents = _start_robots(plan, sup)
            _wait_presence(session, keys.TASKNET_PRESENCE_PATTERN, 120, sup, infra)
            _wait_presence(session, keys.ORCHESTRATOR_PRESENCE, 60, sup, infra)
            phases["infra_up_s"] = round(plan.elapsed(), 2)
            plan.log(f"TaskNet responder, orchestrator and {plan.config.workers} worker(s) up")
            timed_out = _wait_for_robots(plan, sup, agents, infra)
            rounds.append({"round": 1, "jobs": dict(watch.jobs)})
            for round_no in range(2, plan.config.rounds + 1):
                if timed_out or _failed(agents):
                    break
                phases[f"round{round_no}_start_s"] = round(plan.elapsed(), 2)
                timed_out, labelling, agents = _later_round(plan, sup, infra, round_no)
                rounds.append({"round": round_no, "jobs": dict(watch.jobs), "labelling": labelling})
            sub.undeclare()
            phases["robots_done_s"] = round(plan.elapsed(), 2)
        failed = {} if timed_out else _failed(agents)
        for rid, c in failed.items():
            _log(f"{rid} exited with {c.proc.returncode}:\n{c.tail()}", plan.as_json)
    return timed_out, failed


def _round_robots(plan: _Plan, round_no: int, jobs: dict) -> list[dict]:
    """Every robot's line (robot_result) after round ``round_no``."""
    out = []
    for rid, env in plan.robots:
        path = plan.report_path(rid, round_no)
        summary = json.loads(path.read_text()) if path.is_file() else {"robot_id": rid, "environment": env}
        job = jobs.get(rid)
        if job is not None and job.get("state") == "succeeded":
            m = job.get("metrics") or {}
            job = {**job, "seconds": job.get("seconds")}
            job.setdefault("metrics", m)
        out.append(robot_result(summary, job))
    return out


def _results(plan: _Plan, rounds: list[dict], phases: dict, timed_out: bool) -> dict:
    """The demo's results: every robot's line (robot_result) after the last round, the
    registry's job timings, with more than one round each round's lines and gains, and, with
    ``report``, the HTML report."""
    phases["stopped_s"] = round(plan.elapsed(), 2)
    results = {"wall_s": round(plan.elapsed(), 2), "timed_out": timed_out, "phases": phases, "router": plan.router,
               "secure": bool(plan.creds), "config": asdict(plan.config),
               "robots": [], "logs": str(plan.out / "logs"), "report": None}
    per_round = [{"round": rd["round"], "robots": _round_robots(plan, rd["round"], rd["jobs"]),
                  **({"labelling": rd["labelling"]} if "labelling" in rd else {})} for rd in rounds]
    results["robots"] = per_round[-1]["robots"] if per_round else _round_robots(plan, 1, {})
    _fill_job_seconds(results, plan.registry, str(plan.out / "artifacts"))
    if plan.config.rounds > 1:
        results["rounds"] = per_round
        results["round_gains"] = round_gains(per_round)
    if plan.config.report:
        from fleet.demo.report import write_report

        results["report"] = str(write_report(results, plan.out / "report"))
    results["wall_s"] = round(plan.elapsed(), 2)
    return results


def run_demo(config: DemoConfig, as_json: bool = False) -> int:
    """Exit code: 0 every robot finished with results, 1 a failure, 2 bad configuration."""
    t_start = time.monotonic()
    try:
        envs, r2s = _check_inputs(config)
    except _BadConfig as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    plan = _Plan.fresh(config, as_json, t_start, envs, r2s)
    watch = _JobWatch(plan)
    phases: dict[str, float] = {}
    rounds: list[dict] = []
    with _signals_end_demo():
        try:
            timed_out, failed = _run_fleet(plan, watch, phases, rounds)
        except KeyboardInterrupt:
            print("\ninterrupted: stopping every demo process", file=sys.stderr)
            return 130
        except Exception as e:
            print(f"error: demo failed: {type(e).__name__}: {e}\nlogs: {plan.out / 'logs'}", file=sys.stderr)
            return 1
    results = _results(plan, rounds, phases, timed_out)
    if as_json:
        print(json.dumps(results, indent=1, default=float))
    else:
        print_table(results)
    ok = (not failed and not timed_out and len(rounds) == config.rounds
          and all(r["eval_frames"] for rd in results.get("rounds", [results]) for r in rd["robots"]))
    return 0 if ok else 1


def _fill_job_seconds(results: dict, registry_url: str, artifact_root: str) -> None:
    """Adaptation seconds come from the job results stored in the registry."""
    try:
        from fleet.services.registry_access import open_registry

        store = open_registry(registry_url, artifact_root)
    except Exception:
        return
    try:
        for r in results["robots"]:
            try:
                jobs = store.jobs.list(robot_id=r["robot_id"], page_size=10).items
            except LookupError:  # a robot that never onboarded is not in the registry
                continue
            done = [j for j in jobs if j.state == "succeeded"]
            if done:
                res = done[0].result or {}
                r["timings"]["adaptation_s"] = res.get("seconds")
                r["timings"]["job_total_s"] = res.get("seconds_total")
                r["gate"] = res.get("outcome", r["gate"])
                r["gate_reason"] = res.get("reason", r["gate_reason"])
                r["heldout_at_adaptation"] = res.get("metrics", r["heldout_at_adaptation"])
            failed = [j for j in jobs if j.state == "failed"]
            if failed and not done:
                r["job_error"] = (failed[0].error or "")[:500]
    finally:
        store.close()
