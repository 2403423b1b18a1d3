"""The TaskNet client robots and the fleet use: find responders, ask one for proposals, retry
another when one times out or is busy.

    with connect("tcp/127.0.0.1:7447") as tasknet:          # opens and owns a session
        proposals, meta = tasknet.propose(frame_bgr, k=100)  # float32 [n, 7], ProposalsMeta

or, on a session the caller already has: ``TaskNetClient(session, timeout_s=2.0)``.

Discovery: responders announce themselves with a liveliness token on
``fleet/presence/tasknet/<id>``; a liveliness subscriber with ``history=True`` sees those that
exist already and those that come and go (a killed process disappears within milliseconds).
Each responder has its own key (docs/zenoh.md#one-key-per-responder), so the client spreads requests
round-robin and, when one does not answer in time or answers ``busy``/``internal``, puts it on
a short cool-down (the responder's retry-after when its ``busy`` carries one) and tries the
next; with ``busy_wait_s`` > 0, a request every responder refused ``busy`` waits out the
shortest retry-after and is asked again, within that budget. Input errors (``bad_image``, ``bad_k``, ``too_large``...)
are not retried: another responder would answer the same.

Free of torch on purpose (robots may not carry it); cv2 only to encode ndarray frames.
"""
from __future__ import annotations

import contextlib
import itertools
import threading
import time
import uuid
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from perception_common.transport import keys, wire
from perception_common.transport.request import read_reply
from perception_common.transport.zenoh_config import open_client

__all__ = ["RETRYABLE", "BUSY_ROUNDS", "TaskNetError", "NoResponderError", "ProposalsMeta",
           "TaskNetClient", "open_session", "connect"]

RETRYABLE = frozenset({"busy", "internal", "timeout", "no_reply", "bad_reply"})
BUSY_ROUNDS = 100  # at most this many waits on busy responders per request (besides busy_wait_s)


def _unconsolidated() -> Any:
    """One responder sends one reply per query, so there is nothing to consolidate; Zenoh's
    default (latest per key) holds a reply back until the query's final message arrives, which
    costs ~0.1 ms per round trip here (measured)."""
    import zenoh

    return zenoh.ConsolidationMode.NONE


class TaskNetError(wire.CodedError, RuntimeError):
    """A proposals request that failed. ``code``: the responder's ErrorReply code, or
    ``timeout`` / ``no_reply`` / ``bad_reply`` / ``no_responder`` / ``deadline`` (the caller's
    deadline passed first) on the client side."""

    def __init__(self, code: str, message: str, responder_id: str | None = None,
                 retry_after_s: float | None = None) -> None:
        # retry_after_s: a busy responder's hint of when to ask it again
        super().__init__(code, message, f"[{code}] {message}", retry_after_s)
        self.responder_id = responder_id


class NoResponderError(TaskNetError):
    """No TaskNet responder is announced on the network."""

    def __init__(self, message: str) -> None:
        super().__init__("no_responder", message)


@dataclass
class ProposalsMeta:
    responder_id: str
    model_id: str
    model_version: str
    image_width: int
    image_height: int
    inference_ms: float  # the responder's model call (shared by batch_size requests)
    round_trip_ms: float  # the client's whole query, encode excluded
    request_id: str
    batch_size: int
    server_ms: float  # the responder's intake-to-reply time (queue + decode + model + encode)
    attempts: int  # 1 = the first responder asked answered


class TaskNetClient:
    """Thread-safe: several threads may call ``propose`` on one client."""

    def __init__(
        self,
        session: Any,
        timeout_s: float = 5.0,
        client_id: str | None = None,
        discovery_wait_s: float = 2.0,
        cooldown_s: float = 2.0,
        jpeg_quality: int = 95,
        max_attempts: int | None = None,
        image_format: str = "jpeg",
        responder_ids: list[str] | None = None,
        busy_wait_s: float = 0.0,
    ) -> None:
        import zenoh

        if image_format not in ("jpeg", "png"):
            raise ValueError(f"image_format must be 'jpeg' or 'png' (lossless), got {image_format!r}")
        self.image_format = image_format
        # Only these responders are used (None: any announced one), e.g. to pin a benchmark.
        self.responder_ids = None if responder_ids is None else frozenset(keys.check_id(r, "responder id") for r in responder_ids)
        if client_id is not None:
            keys.check_id(client_id, "client id")
        self.session = session
        self.timeout_s = float(timeout_s)
        self.client_id = client_id
        self.discovery_wait_s = float(discovery_wait_s)
        self.cooldown_s = float(cooldown_s)
        self.jpeg_quality = int(jpeg_quality)
        self.max_attempts = max_attempts
        self.busy_wait_s = float(busy_wait_s)  # 0: a busy refusal from every responder fails at once
        self._lock = threading.Condition()
        self._live: set[str] = set()
        self._queriers: dict[str, Any] = {}
        self._cooldown_until: dict[str, float] = {}
        self._rr = itertools.count()
        self._closed = False
        self._sub = session.liveliness().declare_subscriber(
            keys.TASKNET_PRESENCE_PATTERN, zenoh.handlers.Callback(self._on_presence), history=True
        )

    # -- discovery -------------------------------------------------------------------------
    def _on_presence(self, sample: Any) -> None:
        import zenoh

        rid = keys.responder_from_presence(str(sample.key_expr))
        if self.responder_ids is not None and rid not in self.responder_ids:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._live.add(rid)
                self._cooldown_until.pop(rid, None)
            else:
                self._live.discard(rid)
            self._lock.notify_all()

    def responders(self) -> list[str]:
        """Ids of the responders announced right now, sorted."""
        with self._lock:
            return sorted(self._live)

    def wait_for_responders(self, n: int = 1, timeout_s: float | None = None) -> list[str]:
        """Block until at least ``n`` responders are announced; NoResponderError after the timeout."""
        timeout_s = self.discovery_wait_s if timeout_s is None else timeout_s
        with self._lock:
            if not self._lock.wait_for(lambda: len(self._live) >= n, timeout=timeout_s):
                raise NoResponderError(f"{len(self._live)} TaskNet responder(s) announced after {timeout_s:.1f} s, wanted {n}")
            return sorted(self._live)

    def _candidates(self) -> list[str]:
        """Live responders, round-robin, those cooling down last."""
        with self._lock:
            if not self._live and self.discovery_wait_s > 0:
                self._lock.wait_for(lambda: bool(self._live), timeout=self.discovery_wait_s)
            live = sorted(self._live)
            gone = [r for r in self._queriers if r not in self._live]
            stale = [self._queriers.pop(r) for r in gone]
        for q in stale:  # responders that left: free their queriers
            try:
                q.undeclare()
            except Exception:
                pass
        with self._lock:
            if not live:
                raise NoResponderError(f"no TaskNet responder announced on {keys.TASKNET_PRESENCE_PATTERN}")
            start = next(self._rr) % len(live)
            order = live[start:] + live[:start]
            now = time.monotonic()
            return [r for r in order if self._cooldown_until.get(r, 0) <= now] + [r for r in order if self._cooldown_until.get(r, 0) > now]

    def _querier(self, rid: str) -> Any:
        with self._lock:
            q = self._queriers.get(rid)
            if q is None:
                q = self.session.declare_querier(self._key(rid), timeout=self.timeout_s, consolidation=_unconsolidated())
                self._queriers[rid] = q
            return q

    def _key(self, rid: str) -> str:
        """The client's own key under responder ``rid`` (the responder's fair share is per caller;
        secured, the router admits only the caller's own, fleet/security/access_control.py)."""
        return keys.tasknet_proposals(rid, self.client_id)

    def _cool(self, rid: str, seconds: float | None = None) -> None:
        with self._lock:
            self._cooldown_until[rid] = time.monotonic() + (self.cooldown_s if seconds is None else seconds)

    # -- requests --------------------------------------------------------------------------
    def encode_image(self, image: np.ndarray | bytes | bytearray) -> bytes:
        """BGR uint8 [H, W, 3] (or [H, W] gray) -> JPEG (or PNG, lossless, with
        image_format="png") bytes; bytes pass through unchanged."""
        if isinstance(image, (bytes, bytearray, memoryview)):
            return bytes(image)
        import cv2

        arr = np.asarray(image)
        if arr.dtype != np.uint8 or arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] != 3) or arr.size == 0:
            raise ValueError(f"image must be BGR uint8 [H, W, 3], got {arr.dtype} {arr.shape}")
        if self.image_format == "png":
            ok, buf = cv2.imencode(".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        else:
            ok, buf = cv2.imencode(".jpg", arr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise ValueError(f"could not {self.image_format}-encode the image")
        return buf.tobytes()

    def propose(self, image: np.ndarray | bytes, k: int, timeout_s: float | None = None,
                deadline_s: float | None = None) -> tuple[np.ndarray, ProposalsMeta]:
        """The k most confident proposals of one image from some live responder.

        image: BGR uint8 [H, W, 3] or encoded JPEG/PNG bytes. ``timeout_s``: each responder's
        (None: the client's). ``deadline_s``: the whole call, every responder tried and busy
        wait included, ends within it (a robot's frame that cannot wait longer), else
        TaskNetError ``deadline``. Returns (float32 [n, 7] with n = min(k, the model's
        proposals), ProposalsMeta). Raises NoResponderError if none is announced, TaskNetError
        (``.code``) if the request is refused or every responder tried failed."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"k must be a positive int, got {k!r}")
        end = None if deadline_s is None else time.monotonic() + float(deadline_s)
        request_id = uuid.uuid4().hex[:16]
        try:
            frame = wire.encode(wire.ProposalsRequest(image=self.encode_image(image), k=int(k), request_id=request_id, client_id=self.client_id))
        except wire.WireError as e:  # e.g. an image over one Zenoh message: it would vanish silently
            raise TaskNetError(e.code, str(e)) from None
        busy_until = time.monotonic() + self.busy_wait_s
        if end is not None:
            busy_until = min(busy_until, end)
        for _ in range(BUSY_ROUNDS):
            try:
                return self._propose_once(frame, request_id, timeout_s, end)
            except TaskNetError as e:
                wait = e.retry_after_s
                if e.code != "busy" or wait is None or time.monotonic() + wait > busy_until:
                    raise
                time.sleep(wait)
        raise TaskNetError("busy", f"every responder still busy after {BUSY_ROUNDS} waits")

    def _propose_once(self, frame: bytes, request_id: str, timeout_s: float | None,
                      end: float | None = None) -> tuple[np.ndarray, ProposalsMeta]:
        """One pass over the candidate responders, each asked within what is left before ``end``
        (monotonic; None: no deadline). A TaskNetError ``busy`` raised when every one tried
        refused busy carries the shortest retry-after they gave."""
        candidates = self._candidates()
        if self.max_attempts is not None:
            candidates = candidates[: max(1, self.max_attempts)]
        failures: list[str] = []
        last_code = "no_reply"
        busy_after: list[float | None] = []
        cut_short = False  # the last responder asked had only what was left before the deadline
        for attempt, rid in enumerate(candidates, start=1):
            ask_timeout = timeout_s
            if end is not None:
                left = end - time.monotonic()
                if left <= 0:
                    raise TaskNetError("deadline", f"no answer before the deadline ({attempt - 1} responder(s) tried): "
                                       + "; ".join(failures))
                cut_short = timeout_s is None or left <= timeout_s
                ask_timeout = left if cut_short else timeout_s
            t0 = time.perf_counter()
            try:
                result = self._ask(rid, frame, ask_timeout)
            except TaskNetError as e:
                if e.code not in RETRYABLE:
                    raise
                failures.append(f"{rid}: {e}")
                last_code = e.code
                busy_after.append(e.retry_after_s if e.code == "busy" else None)
                self._cool(rid, e.retry_after_s)
                continue
            rtt = (time.perf_counter() - t0) * 1000.0
            if result.request_id != request_id:
                failures.append(f"{rid}: reply for request {result.request_id}, expected {request_id}")
                last_code = "bad_reply"
                self._cool(rid)
                continue
            meta = ProposalsMeta(
                responder_id=result.responder_id,
                model_id=result.model_id,
                model_version=result.model_version,
                image_width=result.image_width,
                image_height=result.image_height,
                inference_ms=result.inference_ms,
                round_trip_ms=rtt,
                request_id=request_id,
                batch_size=result.batch_size,
                server_ms=result.server_ms,
                attempts=attempt,
            )
            return result.proposals, meta
        # the last try timed out (Zenoh's own error reply) on the time the deadline had left it
        if cut_short and end is not None and (last_code == "timeout" or (last_code == "no_reply" and time.monotonic() >= end - 0.01)):
            raise TaskNetError("deadline", f"no answer before the deadline ({len(candidates)} tried): " + "; ".join(failures))
        all_busy = len(busy_after) == len(candidates) and None not in busy_after
        raise TaskNetError("busy" if all_busy else last_code,
                           f"no responder answered ({len(candidates)} tried): " + "; ".join(failures),
                           retry_after_s=min(busy_after) if all_busy else None)

    def propose_many(self, images: list, k: int, parallel: int = 8) -> list[tuple[np.ndarray, ProposalsMeta]]:
        """``propose`` for many images with up to ``parallel`` queries in flight (so the
        responders' micro-batching and several responders serve them at once). Results in
        input order; the first failure is raised after the others finish."""
        if not images:
            return []
        with ThreadPoolExecutor(max_workers=max(1, min(int(parallel), len(images))), thread_name_prefix="tasknet-client") as pool:
            futures = [pool.submit(self.propose, img, k) for img in images]
            return [f.result() for f in futures]

    def _ask(self, rid: str, frame: bytes, timeout_s: float | None) -> wire.ProposalsReply:
        """One query to one responder -> its ProposalsReply, or TaskNetError."""
        try:
            if timeout_s is None:
                replies = self._querier(rid).get(payload=frame)
            else:
                replies = self.session.get(self._key(rid), payload=frame, timeout=float(timeout_s),
                                           consolidation=_unconsolidated())
            reply = next(iter(replies), None)
        except Exception as e:  # ZError: querier undeclared as its responder left, session closing
            raise TaskNetError("no_reply", f"query failed: {e}", rid) from None
        if reply is None:  # no queryable on the key (it just left): zero replies, no error
            raise TaskNetError("no_reply", "no queryable answered", rid)
        try:
            return read_reply(reply, wire.ProposalsReply)
        except wire.CodedError as e:
            # timeout / no_reply here are Zenoh's own error replies, i.e. the query timed out
            late = e.code in ("timeout", "no_reply")
            raise TaskNetError(e.code, f"{e.message} after {timeout_s or self.timeout_s:.1f} s" if late else e.message,
                               rid, e.retry_after_s) from None

    # -- lifecycle -------------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare the subscriber and queriers (the session stays the caller's)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            queriers = list(self._queriers.values())
            self._queriers.clear()
        for entity in [self._sub, *queriers]:
            try:
                entity.undeclare()
            except Exception:
                pass

    def __enter__(self) -> TaskNetClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def open_session(router_endpoint: str | None = None, connect_timeout_ms: int = 10_000, credentials: str | None = None) -> Any:
    """A Zenoh client session to the fleet's router (loopback config from zenoh_config);
    ``credentials``: an identity folder (mutual TLS, perception_common/transport/security.py).
    The caller must close it."""
    return open_client(router_endpoint, connect_timeout_ms, credentials)


@contextlib.contextmanager
def connect(router_endpoint: str | None = None, connect_timeout_ms: int = 10_000, credentials: str | None = None,
            **client_kwargs: Any) -> Iterator[TaskNetClient]:
    """A TaskNetClient on its own session, both closed on exit."""
    session = open_session(router_endpoint, connect_timeout_ms, credentials)
    try:
        with TaskNetClient(session, **client_kwargs) as client:
            yield client
    finally:
        session.close()
