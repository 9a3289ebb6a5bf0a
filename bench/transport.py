"""Transport benchmark of the service (not a test): ``python bench/transport.py [--actors 2]``.

1. **transitions/s into one learner**: this process publishes transition batches (as an actor would,
   tagged with the other role's phase so the learner only ingests) to a real ``learner_protagonist``
   process, until its status shows it ingested them all.
2. **actor loop overhead over the bare env step**: real actor processes, free-running (this process
   plays coordinator and learners: it announces the phase with no credits and serves weights), their
   steps/s from their status, against ``env.step`` + numpy inference in a bare loop here.
3. **weight propagation latency**: this process publishes a new protagonist version and polls every
   actor's status until all act with it (publish -> in use at every actor; includes one status query).

Everything on 127.0.0.1, through an in-process Zenoh router, in the open mode (``service.insecure``: the
benchmark's own router has no access control). ``--quick`` (under a minute) takes fewer batches, shorter
windows and fewer versions. The last line is ``transitions_per_s: X``.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.arl.episode import to_env_action  # noqa: E402
from common.envs.factory import make_env  # noqa: E402
from common.keys import RunKeys  # noqa: E402
from common.messages import PhaseAnnouncement, Tickets, TransitionBatch, Weights, encode  # noqa: E402
from common.sac.numpy_policy import NumpyPolicy  # noqa: E402
from common.service_config import load_service_config  # noqa: E402
from common.zenoh_session import loopback_client_config, open_loopback_router, open_session  # noqa: E402
from services.launch import query_status  # noqa: E402

RUN = "bench"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start(module: str, cfg: Path, port: int, run_dir: Path, pid: str) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", module, "--config", str(cfg), "--connect",
                             f"tcp/127.0.0.1:{port}", "--run-dir", str(run_dir), "--id", pid],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def wait_status(session: zenoh.Session, keys: RunKeys, service: str, n: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while len(query_status(session, keys, service, 0.5)) < n:
        if time.monotonic() > deadline:
            raise RuntimeError(f"{service}: fewer than {n} answered")
        time.sleep(0.1)


def random_policy_arrays(obs_dim: int, act_dim: int, hidden: list[int], seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    dims = [obs_dim, *hidden, 2 * act_dim]
    out = {}
    for i in range(len(dims) - 1):
        out[f"weights.{i}"] = (rng.standard_normal((dims[i], dims[i + 1])) * 0.1).astype(np.float32)
        out[f"biases.{i}"] = np.zeros(dims[i + 1], np.float32)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "configs" / "smoke.yaml"))
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--batches", type=int, default=None, help="default 2000 (--quick: 400)")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--versions", type=int, default=None, help="weight versions timed (default 100, --quick: 30)")
    p.add_argument("--quick", action="store_true", help="a short run (under a minute)")
    args = p.parse_args()
    args.batches = args.batches or (400 if args.quick else 2000)
    args.versions = args.versions or (30 if args.quick else 100)
    window_s = 1.5 if args.quick else 3.0
    work = Path(tempfile.mkdtemp(prefix="arl-bench-"))
    data = yaml.safe_load(Path(args.config).read_text())
    data.setdefault("service", {}).update(run_id=RUN, max_lag_steps=0, linger_s=0.2, insecure=True)
    cfg_path = work / "config.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    cfg = load_service_config(cfg_path)
    env = make_env(cfg.env)
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    keys = RunKeys(RUN)
    port = free_port()
    block = zenoh.CongestionControl.BLOCK
    procs: list[subprocess.Popen[bytes]] = []
    with open_loopback_router(port), open_session(loopback_client_config(port)) as session:
        try:
            # 1. transitions/s into one learner
            procs.append(start("services.learner_protagonist", cfg_path, port, work, "learner_protagonist"))
            wait_status(session, keys, "learner_protagonist", 1)
            n = args.batch
            pub = session.declare_publisher(keys.transitions("protagonist", "bench"), congestion_control=block)
            rng = np.random.default_rng(0)
            payloads = [encode(TransitionBatch(
                run_id=RUN, role="protagonist", actor_id="bench", seq=i, iteration=0, phase="adversary",
                episode_ids=np.zeros(n, np.int64), policy_versions=np.zeros(n, np.int64),
                obs=rng.random((n, obs_dim), np.float32), actions=rng.random((n, act_dim), np.float32),
                rewards=rng.random(n, np.float32), next_obs=rng.random((n, obs_dim), np.float32),
                terminated=np.zeros(n, bool), truncated=np.zeros(n, bool))) for i in range(args.batches)]
            t0 = time.perf_counter()
            for data_bytes in payloads:
                pub.put(data_bytes)
            total = args.batches * n
            while True:
                st = query_status(session, keys, "learner_protagonist", 0.5)
                if st and st[0].counters["ingested"] >= total:
                    break
                time.sleep(0.005)
            ingest_s = time.perf_counter() - t0
            transitions_per_s = total / ingest_s
            print(f"learner ingest: {total} transitions in {args.batches} batches of {n} "
                  f"({len(payloads[0])} bytes each) in {ingest_s:.2f} s: {transitions_per_s:,.0f} transitions/s")

            # 2-3. actors, free-running; this process plays coordinator and learners
            tensors = random_policy_arrays(obs_dim, act_dim, cfg.protagonist.hidden, 0)
            held: dict[str, bytes] = {}

            def weights(role: str, version: int) -> bytes:
                return encode(Weights(run_id=RUN, role=role, net="policy", version=version,  # type: ignore[arg-type]
                                      tensors=tensors, meta={}))

            def phase(seq: int) -> bytes:
                return encode(PhaseAnnouncement(run_id=RUN, seq=seq, iteration=0, iterations=1,
                                                phase="protagonist", quota=10**9, counted=0, adversary_version=1,
                                                protagonist_version=1, value_version=0, credits=None, tickets=None,
                                                eval_round=0, eval_version=0, eval_starts=None))

            held[keys.phase] = phase(0)
            held[keys.weights("protagonist")] = weights("protagonist", 1)
            held[keys.weights("adversary")] = weights("adversary", 1)
            for key in list(held):
                session.declare_queryable(key, lambda q, key=key: q.reply(key, held[key]))

            def no_tickets(query: zenoh.Query) -> None:  # free-running: an actor only binds its id, gets none
                actor = str(query.key_expr).rsplit("/", 1)[-1]
                query.reply(str(query.key_expr), encode(Tickets(run_id=RUN, actor_id=actor, secret="", iteration=0,
                                                                phase="protagonist", ids=())))

            session.declare_queryable(keys.tickets_sub(), no_tickets)
            wpub = session.declare_publisher(keys.weights("protagonist"), congestion_control=block)
            for i in range(args.actors):
                procs.append(start("services.actor", cfg_path, port, work, f"actor-{i}"))
            wait_status(session, keys, "actor", args.actors)
            time.sleep(window_s * 2 / 3)
            before = {s.process_id: s.counters["steps"] for s in query_status(session, keys, "actor")}
            t0 = time.perf_counter()
            time.sleep(window_s)
            after = {s.process_id: s.counters["steps"] for s in query_status(session, keys, "actor")}
            dt = time.perf_counter() - t0
            actor_rates = [(after[a] - before[a]) / dt for a in before]

            policy = NumpyPolicy(tensors, seed=0)
            obs, _ = env.reset(seed=0)
            steps, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < window_s:
                action = policy.act(obs)
                obs, _, terminated, truncated, _ = env.step(to_env_action(action, env.action_space))
                steps += 1
                if terminated or truncated:
                    obs, _ = env.reset()
            bare = steps / (time.perf_counter() - t0)
            per_actor = float(np.mean(actor_rates))
            print(f"actor: {per_actor:,.0f} steps/s per actor ({args.actors} actors, free-running) vs bare env step + "
                  f"numpy policy {bare:,.0f} steps/s: overhead {1e6 / per_actor - 1e6 / bare:.0f} us a step")

            latencies = []
            for version in range(2, 2 + args.versions):
                t0 = time.perf_counter()
                wpub.put(weights("protagonist", version))
                held[keys.weights("protagonist")] = weights("protagonist", version)
                while True:
                    sts = query_status(session, keys, "actor", 0.5)
                    if len(sts) == args.actors and all(s.counters["protagonist_version"] >= version for s in sts):
                        break
                latencies.append(time.perf_counter() - t0)
                time.sleep(0.05)
            lat = np.array(latencies) * 1e3
            print(f"weight propagation (publish -> in use at all {args.actors} actors, incl. one status query): "
                  f"median {np.median(lat):.1f} ms, p99 {np.percentile(lat, 99):.1f} ms, max {lat.max():.1f} ms "
                  f"over {len(lat)} versions")
            session.put(keys.phase, encode(PhaseAnnouncement(
                run_id=RUN, seq=1, iteration=0, iterations=1, phase="done", quota=0, counted=0,
                adversary_version=1, protagonist_version=1 + args.versions, value_version=0, credits=None, tickets=None,
                eval_round=0, eval_version=0, eval_starts=None)),
                congestion_control=block)
        finally:
            for proc in procs:
                proc.terminate()
            for proc in procs:
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
    env.close()
    print(f"transitions_per_s: {transitions_per_s:.0f}")


if __name__ == "__main__":
    main()
