"""Project-wide test fixtures, and the guard against Zenoh's hang at exit.

A Zenoh session with Python callbacks that is still open when the interpreter shuts down hangs
the process forever (docs/zenoh.md#close-every-session), even after a failed test. Sessions the
tests open themselves come from the fixtures below, which close them. Tests whose code under test
opens its own sessions (a CLI ``main`` in a thread) use ``record_zenoh_sessions``: while that
test runs, ``zenoh.open`` is wrapped to record each session, and whatever the test left open is
closed at its teardown (with a warning naming how many were left).

Fixtures:
- ``router_endpoint`` (session scope): a real Zenoh router (mode router, in this process) on a
  free loopback port; its ``tcp/127.0.0.1:<port>`` endpoint.
- ``zenoh_session``: a client session connected to ``router_endpoint``, closed after the test.
- ``open_session``: factory ``open_session() -> session`` for tests needing several clients;
  all closed after the test.
- ``supervisor``: the fleet's process launcher for tests that run real processes (a router:
  ``supervisor.start("router", ["router", "--listen", ep, "--credentials", ROOT])``); all
  stopped after the test.
- ``record_zenoh_sessions``: the leak guard described above.
- ``migrated_registry`` (session scope): factory ``migrated_registry(path) -> sqlite URL`` of a
  new registry file already at the newest schema.
- ``secure_fleet`` (session scope): fleet credentials (CA, signing key, the identities in
  ``SECURE_IDENTITIES``) and a real router with mutual TLS and the generated access control
  on a free ``tls/127.0.0.1`` port (``SecureFleet``).
- ``secure_session``: factory ``secure_session(role, id) -> session`` with that identity; all
  closed after the test (``module_secure_sessions``: the same for a module-scoped fixture).

`make test` runs the suite on two pytest-xdist workers, a test file each at a time; the hooks
below queue each test module's long commands (tests/early_commands.py) once for both.

Helpers that wait on a condition instead of a fixed time (docs/zenoh.md#declarations-propagate):
``wait_for_token(session, key)`` (a liveliness token is visible) and
``wait_for_subscriber(session, key)`` (a subscriber on ``key`` has reached the router) and
``wait_until(predicate)`` (state that another thread changes), and ``router_round_trip(session,
key)`` (the router has processed everything ``session`` sent so far: the barrier that lets a
test assert that a refused message did NOT arrive without waiting a fixed time).
"""
from __future__ import annotations

import logging
import os
import shutil
import sys
import threading
from pathlib import Path

import pytest
import zenoh
from conditions import wait_for

from adapter_registry.opening import open_store
from fleet.security.access_control import access_control_for_root
from fleet.security.credentials import identity_folder, init_fleet, issue
from fleet.services.supervisor import Supervisor
from perception_common.runtime.child_processes import die_with_parent
from perception_common.transport import keys, wire
from perception_common.transport.router import open_router
from perception_common.transport.zenoh_config import client_config, free_loopback_port

DECLARATION_TIMEOUT_S = 10.0


def wait_until(predicate, timeout_s: float = DECLARATION_TIMEOUT_S, what: str = "condition") -> None:
    """Poll ``predicate()`` until it is true (a state another thread changes without an event)."""
    assert wait_for(predicate, timeout_s, poll_s=0.01), f"{what} not reached within {timeout_s:.0f}s"


def wait_for_token(session, key: str, timeout_s: float = DECLARATION_TIMEOUT_S) -> None:
    """Block until a liveliness token on ``key`` is visible to ``session``."""
    seen = threading.Event()

    def on_sample(sample) -> None:
        if str(sample.key_expr) == key and sample.kind == zenoh.SampleKind.PUT:
            seen.set()

    sub = session.liveliness().declare_subscriber(key, on_sample, history=True)
    try:
        assert seen.wait(timeout_s), f"no liveliness token on {key} within {timeout_s:.0f}s"
    finally:
        sub.undeclare()


def wait_for_subscriber(session, key: str, timeout_s: float = DECLARATION_TIMEOUT_S) -> None:
    """Block until a subscriber on ``key`` is known to the router (a publisher's matching
    status, docs/zenoh.md#declarations-propagate)."""
    matched = threading.Event()
    pub = session.declare_publisher(key)
    listener = pub.declare_matching_listener(lambda status: status.matching and matched.set())
    try:
        if not pub.matching_status.matching:
            assert matched.wait(timeout_s), f"no subscriber on {key} within {timeout_s:.0f}s"
    finally:
        listener.undeclare()
        pub.undeclare()


def router_round_trip(session, key: str, timeout_s: float = DECLARATION_TIMEOUT_S) -> None:
    """Block until the router answers a liveliness query of ``session`` on ``key`` with at least
    one token (so ``session`` must be allowed to watch ``key``, and a token must exist there).

    A session's messages reach the router over one link and are processed in order, so once the
    answer is back the router has also handled every put, query and declaration ``session`` sent
    before it: dropped it, or queued it to its subscribers ahead of anything routed later. A test
    that shows a refused message did not arrive does this on the refused sender, then sends an
    allowed message to the same receiver and waits for that one (no fixed window)."""
    replies = wait_for(lambda: [r for r in session.liveliness().get(key, timeout=2.0) if r.ok is not None], timeout_s)
    assert replies, f"no liveliness reply on {key} within {timeout_s:.0f}s"


@pytest.fixture
def record_zenoh_sessions(monkeypatch):
    """While the test runs, record every session ``zenoh.open`` makes; close the leftovers after."""
    opened, lock = [], threading.Lock()
    original = zenoh.open

    def recording_open(*args, **kwargs):
        session = original(*args, **kwargs)
        with lock:
            opened.append(session)
        return session

    monkeypatch.setattr(zenoh, "open", recording_open)
    yield opened
    monkeypatch.undo()
    leftovers = [s for s in opened if not s.is_closed()]
    for session in reversed(leftovers):
        _close_quietly(session)
    if leftovers:
        print(f"\nconftest: closed {len(leftovers)} zenoh session(s) left open by the test", file=sys.stderr)


def _close_quietly(session) -> None:
    try:
        session.close()
    except Exception:  # already closed with its router
        pass


def pytest_configure(config) -> None:
    # The test process is the entry point of everything it runs in-process (trainings, the
    # services of the e2e test): one OpenMP / torch thread, set before torch is imported. On the
    # shared 2-core machines intra-op threads mostly spin-wait on each other (see
    # AdaptationConfig.threads); child processes get the same from the supervisor.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if hasattr(config, "workerinput"):
        # An xdist worker goes with its controller (a killed `make test`): otherwise execnet only
        # interrupts it, which a test stuck in a Zenoh call outlives. The processes a worker
        # started go with it (perception_common/runtime/child_processes.py).
        die_with_parent(os.getppid())


@pytest.fixture(autouse=True)
def _torch_threads_restored():
    """Tests that run a CLI verb in-process get its torch.set_num_threads (an entry point's
    setting); put back the suite's one thread after each, so a later training in the same worker
    does not spin-wait on a second thread (under load, a 3 s training test ran past its 180 s
    timeout after `fleet tasknet train`'s CLI test had left 2 threads in its worker)."""
    yield
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _root_logging_restored():
    """Tests that run a CLI verb in-process get its configure_logging (an entry point's setting):
    a handler on the stderr that pytest captured for that test and closes after it. Put back the
    root logger as it was, so a later test's log records do not hit a closed stream."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    if root.handlers != handlers or root.level != level:
        for h in list(root.handlers):
            root.removeHandler(h)
        for h in handlers:
            root.addHandler(h)
        root.setLevel(level)


@pytest.hookimpl(tryfirst=True)
def pytest_sessionstart(session) -> None:
    """Under pytest-xdist, the controller rewrites the test modules' asserts once, into the cache
    pytest reads them from (tests/__pycache__), before it starts the workers: on a fresh
    checkout each worker would otherwise rewrite every module itself (~4.5 CPU-s each)."""
    config = session.config
    if not hasattr(config, "workerinput") and config.pluginmanager.hasplugin("dsession") and not sys.dont_write_bytecode:
        _rewrite_test_modules(config)


def _rewrite_test_modules(config) -> None:
    """What pytest's import hook does for each test module it imports, without importing it."""
    from _pytest.assertion import rewrite

    try:
        state = config.stash[rewrite.assertstate_key]
        for fn in _collected_files(config):
            cache_dir = rewrite.get_cache_dir(fn)
            pyc = cache_dir / (fn.name[:-3] + rewrite.PYC_TAIL)
            if rewrite._read_pyc(fn, pyc) is None and rewrite.try_makedirs(cache_dir):
                source_hash, code = rewrite._rewrite_test(fn, config)
                rewrite._write_pyc(state, code, source_hash, pyc)
    except Exception:  # pytest's internals moved (private API): the workers rewrite the modules, as before
        return


def _collected_files(config) -> list[Path]:
    """The test modules (test_*.py, the project's naming) and conftest files under the run's arguments."""
    files: set[Path] = set()
    for arg in config.args:
        path = Path(config.invocation_params.dir, arg.split("::")[0])
        found = path.rglob("*.py") if path.is_dir() else [path]
        files.update(fn.resolve() for fn in found if fn.name.startswith("test_") or fn.name == "conftest.py")
    return sorted(f for f in files if f.is_file())


def _needs_early_commands(item) -> bool:
    """Whether ``item`` is an integration test of a module with ``EARLY_COMMANDS``: the long
    commands are theirs (a real export, the wheel, a training run), so a module's fast tests
    alone (`make test`) start none of them."""
    module = getattr(item, "module", None)
    return bool(getattr(module, "EARLY_COMMANDS", None)) and item.get_closest_marker("integration") is not None


def pytest_collection_modifyitems(session, config, items) -> None:
    """The tests that need ``EARLY_COMMANDS`` run last (otherwise in file order), so that their
    commands have the rest of the suite to finish on the other core."""
    items.sort(key=_needs_early_commands)


def pytest_collection_finish(session) -> None:
    """Queue the ``EARLY_COMMANDS`` of the modules with a selected test that needs them
    (tests/early_commands.py)."""
    if session.config.option.collectonly:
        return
    # lazy: pytest_sessionfinish stops early commands only where this import made them possible
    import early_commands

    # a pytest-xdist worker shares them with the other workers; one process keeps its own
    early_commands.configure(_shared_early_folder(session.config) if hasattr(session.config, "workerinput") else None)
    modules = {item.module for item in session.items if _needs_early_commands(item)}
    for module in sorted(modules, key=lambda m: m.__name__):
        for name, builder in getattr(module, "EARLY_COMMANDS", {}).items():
            early_commands.start(name, builder)


def _shared_early_folder(config) -> Path:
    """The early commands' folder that the xdist workers of this run share: inside the run's
    base temp folder, whose popen-gwN sub-folders are the workers' own."""
    base = config._tmp_path_factory.getbasetemp()
    return (base.parent if hasattr(config, "workerinput") else base) / "early-commands"


def pytest_sessionfinish(session) -> None:
    if "early_commands" in sys.modules:
        cut_short = bool(session.shouldfail or session.shouldstop)
        sys.modules["early_commands"].stop_all(let_others_finish=hasattr(session.config, "workerinput") and not cut_short)
    if not hasattr(session.config, "workerinput") and session.config.pluginmanager.hasplugin("dsession"):
        # the xdist controller, once every worker is done: the exports and the wheel (~60 MB)
        shutil.rmtree(_shared_early_folder(session.config), ignore_errors=True)


@pytest.fixture(scope="session")
def migrated_registry(tmp_path_factory):
    """Factory ``migrated_registry(path) -> sqlite URL``: a new registry file at ``path`` whose
    schema is already at the newest migration, copied from one database migrated once for the
    session (migrating a new file costs ~20 ms of Alembic; a copy a fraction of one). Tests of
    the migrations themselves start from empty files instead (tests/test_registry_migrations.py)."""
    template = tmp_path_factory.mktemp("registry-template") / "registry.db"
    open_store(f"sqlite:///{template}", template.parent / "artifacts").close()  # closing checkpoints the WAL

    def make(path) -> str:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(template, path)
        return f"sqlite:///{path}"

    return make


@pytest.fixture(scope="session")
def router_endpoint():
    """A real Zenoh router on a free loopback port, for the whole test session."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = open_router(endpoint)
    try:
        yield endpoint
    finally:
        router.close()


def _close_all(sessions: list) -> None:
    """Close a test's sessions, newest first (one that failed to close does not stop the rest)."""
    for s in reversed(sessions):
        _close_quietly(s)


def _sessions(config_for):
    """A fixture's body: yields ``make(*args)``, which opens a client session on
    ``config_for(*args)``; every session it opened is closed afterwards."""
    sessions: list = []

    def make(*args, **kwargs):
        s = zenoh.open(config_for(*args, **kwargs))
        sessions.append(s)
        return s

    yield make
    _close_all(sessions)


def _plain_config(router_endpoint: str):
    return lambda endpoint=None: client_config(endpoint or router_endpoint, connect_timeout_ms=5000)


@pytest.fixture
def open_session(router_endpoint):
    """Factory of client sessions on ``router_endpoint``; all closed after the test."""
    yield from _sessions(_plain_config(router_endpoint))


@pytest.fixture
def no_champion_yet(open_session):
    """Factory ``no_champion_yet(robot_id)``: an orchestrator stand-in on ``router_endpoint``
    that answers that robot's adapter fetches "not_found" (no champion yet), as the real one
    does for a new robot. For agent tests without an orchestrator: an agent's catch-up fetch at
    start otherwise goes unanswered, and its stop() waits out the fetch's retries (~1 s)."""
    session = open_session()

    def answer(query) -> None:
        query.reply_err(wire.encode(wire.ErrorReply("not_found", "no champion yet")))

    def declare(robot_id: str):
        key = keys.adapter_fetch(robot_id)
        queryable = session.declare_queryable(key, answer, complete=True)
        probe = wire.encode(wire.AdapterFetchRequest(robot_id))
        assert wait_for(lambda: list(session.get(key, payload=probe, timeout=2.0))), f"stand-in on {key} not reachable"
        return queryable

    return declare


@pytest.fixture
def zenoh_session(open_session):
    """One client session connected to ``router_endpoint``."""
    return open_session()


@pytest.fixture
def supervisor(tmp_path):
    """The fleet's process launcher (``fleet.services.supervisor``) with its logs under
    ``tmp_path``; every process it started is stopped after the test."""
    with Supervisor(tmp_path / "logs") as sup:
        yield sup


# Every identity the secured tests use; the router's access control is generated from them at
# start, as `fleet router --credentials` does.
SECURE_IDENTITIES = (
    [("router", "main"), ("orchestrator", "main"), ("worker", "w1"), ("responder", "oracle-0"), ("observer", "probe"),
     ("ros", "viewer")]
    + [("robot", r) for r in ("r1", "r2", "r3", "rbad", "x", "y", "w", "victim")]
)


class SecureFleet:
    """Credentials root + a running secured router (in this process)."""

    def __init__(self, root: Path, endpoint: str):
        self.root = root
        self.endpoint = endpoint

    def identity(self, role: str, ident: str) -> str:
        return str(identity_folder(self.root, role, ident))


@pytest.fixture(scope="session")
def secure_fleet(tmp_path_factory):
    root = tmp_path_factory.mktemp("credentials")
    init_fleet(root)
    for role, ident in SECURE_IDENTITIES:
        issue(root, role, ident)
    fleet = SecureFleet(root, f"tls/127.0.0.1:{free_loopback_port()}")
    router = open_router(fleet.endpoint, fleet.identity("router", "main"), access_control_for_root(root))
    try:
        yield fleet
    finally:
        router.close()


def _secure_config(fleet: SecureFleet):
    """-> ``config(role, id, endpoint=None)``: a mutual-TLS client config with that identity."""
    return lambda role, ident, endpoint=None: client_config(endpoint or fleet.endpoint, 5000, fleet.identity(role, ident))


@pytest.fixture
def secure_session(secure_fleet):
    """Factory ``secure_session(role, id, endpoint=None)`` of mutual-TLS client sessions."""
    yield from _sessions(_secure_config(secure_fleet))


@pytest.fixture(scope="module")
def module_secure_sessions(secure_fleet):
    """``secure_session`` for module-scoped fixtures: all closed after the module."""
    yield from _sessions(_secure_config(secure_fleet))
