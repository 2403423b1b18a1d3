"""Zenoh overhead of one TaskNet proposals query through the router, against in-process
inference of the same frame (target: <= 1 ms median).

Processes: a router (`fleet router`), a responder (`python -m cloud_tasknet`, 1 worker, no
batching) and this process, which holds the same model and, for each repetition, times
  (a) in-process: decode the JPEG + model.propose_topk([frame], k)      (what a robot with a
      local TaskNet would pay)
  (b) remote: TaskNetClient.propose(jpeg bytes, k) through the router    (round trip)
one right after the other, so both see the same machine load. Figures:
  overhead       = (b) - (a), paired per repetition, median and p99
  transport      = (b) - the responder's own model time (reply.inference_ms): Zenoh + JPEG
                   decode + queue hand-off in the responder
  outside resp.  = (b) - the responder's intake-to-reply time (reply.server_ms): the router
                   hops and the client's framing alone
  floor          = a bare Zenoh queryable (another process, same router, same request and
                   reply sizes): what Zenoh itself costs on this machine right now

    .venv/bin/python benchmarks/bench_zenoh_overhead.py [--reps 300] [--k 100] [--transport tcp|unix]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import _zenoh_procs as procs  # this script's folder is on sys.path when it runs
import cv2
import numpy as np
import torch
import zenoh

from cloud_tasknet.client import TaskNetClient, open_session
from cloud_tasknet.responder import load_model
from perception_common.runtime.malloc import tune_malloc
from perception_common.transport import wire
from perception_common.transport.zenoh_config import free_loopback_port


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--transport", choices=("tcp", "unix"), default="tcp",
                    help="router link: tcp/127.0.0.1:<free port> (default) or a unix socket in a temp dir")
    ap.add_argument("--torch-threads", type=int, default=1, help="torch threads in both processes (they alternate, never overlap)")
    args = ap.parse_args()

    tune_malloc()  # the responder process does the same (cloud_tasknet.responder.serve): a fair comparison
    torch.set_num_threads(args.torch_threads)
    weights, described = procs.weights_spec()
    frame = procs.bench_frame(0)
    data = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    model = load_model(weights)
    if args.transport == "tcp":
        endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    else:
        endpoint = f"unixsock-stream/{tempfile.mkdtemp(prefix='zbench-')}/router.sock"
    router = procs.start_router(endpoint)
    responder = None
    session = None
    echo = responder = session = None
    try:
        responder = procs.start_responder(endpoint, "bench", weights, "--workers", "1", "--max-batch", "1", "--torch-threads", str(args.torch_threads))
        session = open_session(endpoint)
        client = TaskNetClient(session, timeout_s=10)
        client.wait_for_responders(1, 10)
        remote, meta = client.propose(data, args.k)
        # The floor: a bare queryable in another process answering a reply of the same size
        # through the same router, with no framing, decoding or worker hand-off.
        reply_bytes = len(wire.encode(wire.ProposalsReply(proposals=remote, request_id="x" * 16, model_id=meta.model_id,
                                                          model_version=meta.model_version, image_width=320, image_height=240,
                                                          inference_ms=1.0, responder_id="bench")))
        echo = procs.start_echo(endpoint, "bench/echo", reply_bytes)

        querier = session.declare_querier("bench/echo", timeout=10, consolidation=zenoh.ConsolidationMode.NONE)  # as the client's
        time.sleep(0.3)
        req_frame = wire.encode(wire.ProposalsRequest(image=data, k=args.k, request_id="x" * 16))

        def run_local():
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            return model.propose_topk([img], args.k)[0]

        local_ms, remote_ms, model_ms, server_ms, echo_ms, decode_ms = [], [], [], [], [], []
        for i in range(args.warmup + args.reps):
            td = time.perf_counter()
            cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            t0 = time.perf_counter()
            local = run_local()
            t1 = time.perf_counter()
            remote, meta = client.propose(data, args.k)
            t2 = time.perf_counter()
            # Same pattern for the floor (a model run right before the query: idle Zenoh
            # threads park and wake like they do before the real query).
            run_local()
            t3 = time.perf_counter()
            replies = list(querier.get(payload=req_frame))
            t4 = time.perf_counter()
            assert replies and replies[0].ok is not None
            if i >= args.warmup:
                local_ms.append((t1 - t0) * 1000)
                decode_ms.append((t0 - td) * 1000)
                remote_ms.append((t2 - t1) * 1000)
                model_ms.append(meta.inference_ms)
                server_ms.append(meta.server_ms)
                echo_ms.append((t4 - t3) * 1000)
        same = bool(np.allclose(local, remote, atol=1e-4))
        querier.undeclare()
        client.close()
    finally:
        if session is not None:
            session.close()
        for proc in (echo, responder):
            if proc is not None:
                procs.stop(proc)
        procs.stop(router)

    local_a, remote_a, model_a, server_a = (np.asarray(v) for v in (local_ms, remote_ms, model_ms, server_ms))
    overhead = remote_a - local_a
    transport = remote_a - model_a
    wire_only = remote_a - server_a
    p = procs.percentile
    print(f"model: {described}; frame {frame.shape[1]}x{frame.shape[0]} JPEG {len(data)} bytes; k={args.k}; "
          f"{args.reps} reps; torch threads {args.torch_threads}; CPU; router link {endpoint}")
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the end (other work running skews every figure)")
    print(f"in-process decode+propose    median {p(local_ms, 50):7.2f} ms   p99 {p(local_ms, 99):7.2f} ms")
    print(f"  of which JPEG decode       median {p(decode_ms, 50):7.2f} ms")
    local_model = np.asarray(local_ms) - np.asarray(decode_ms)
    print(f"zenoh query round trip       median {p(remote_ms, 50):7.2f} ms   p99 {p(remote_ms, 99):7.2f} ms")
    print(f"responder's model time       median {p(model_ms, 50):7.2f} ms   p99 {p(model_ms, 99):7.2f} ms")
    print(f"  vs in-process model alone  median {p(list(model_a - local_model), 50):+7.2f} ms   (responder's model time - the same model call here)")
    print(f"responder intake to reply minus model time  median {p(list(server_a - model_a), 50):5.2f} ms   (queue hand-off, frame + JPEG decode, reply encode)")
    print(f"overhead (rtt - in-process)  median {p(list(overhead), 50):7.2f} ms   p99 {p(list(overhead), 99):7.2f} ms   (paired)")
    print(f"transport (rtt - model time) median {p(list(transport), 50):7.2f} ms   p99 {p(list(transport), 99):7.2f} ms")
    print(f"outside responder (rtt - intake-to-reply) median {p(list(wire_only), 50):5.2f} ms   p99 {p(list(wire_only), 99):5.2f} ms")
    print(f"floor: bare zenoh query, same sizes  median {p(echo_ms, 50):7.2f} ms   p99 {p(echo_ms, 99):7.2f} ms   (same router, same pattern)")
    print(f"remote proposals equal in-process ones: {same}")
    print(f"target <= 1 ms median overhead: {'met' if np.median(overhead) <= 1.0 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
