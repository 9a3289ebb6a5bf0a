"""The coordinator process: the Zenoh adapter of :class:`services.coordinator.state.CoordinatorState`.

The core (``state.py``) holds the phase clock, membership, tickets, credits, leases, evaluation rounds
and counts, and decides everything; it sees no Zenoh, no thread and no clock. This loop is the wiring:
the Zenoh callbacks decode-or-drop what arrives; episode reports and liveliness changes are queued for
the loop, which ticks every ~20 ms (``receive -> core -> publish``; a backlog of reports is worked off in
turns of at most :data:`TURN_S`, each followed by the tick); the queryables (phase, weights for late
joiners, tickets, status) answer from the core under one lock, which no turn holds for long. What the
core decides is carried out by :func:`_carry_out`: log lines, ``metrics.jsonl`` (and TensorBoard),
announcements on ``phase``, ``evaluations.json``, ``coordinator_state.json``.

- **Files**: ``metrics.jsonl``, ``coordinator_state.json`` (the clock, counts and seq, written
  atomically at every count so a restart resumes: small, compact), ``evaluations.json`` (at every
  evaluation), figures, ``summary.json``.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from collections import Counter
from dataclasses import asdict
from typing import Any

import yaml
import zenoh

from common.arl.evaluate import write_figures
from common.arl.instruments import cell_graph, evaluation_instruments, starts_as_states
from common.arl.schedule import ADVERSARY, DONE, PROTAGONIST
from common.atomic import atomic_write
from common.config import to_dict
from common.envs.factory import make_env
from common.envs.starts import eval_starts
from common.keys import RunKeys
from common.messages import ACTOR_KINDS, DropCounter, EpisodeReport, Status, Tickets, Weights, decode_or_drop, encode
from common.sac.numpy_policy import NumpyValue
from common.service_config import run_shape
from common.zenoh_session import open_session
from services.coordinator.board import Board
from services.coordinator.state import SERVICE, CoordinatorState, Decisions
from services.guard import network_shapes, weights_fit
from services.runtime import Every, ServiceArgs, env_dims, log, stop_event, write_json_atomic

TICK_S = 0.02
TURN_S = 0.05
"""Longest the loop works off queued episode reports under the core's lock before it ticks and lets the
callbacks and queryables have the lock; a backlog is worked off turn after turn, without the tick's
sleep. Drained whole, a flood's backlog (free-running actors sent about 1,000 reports/s; the coordinator,
then writing its state file per report, worked off 100-300/s on a loaded machine) held the lock for tens of
seconds: no heartbeat, no evaluation starts handed out, and every callback that takes the lock (the
learners' statuses, 20/s each) waited until its Zenoh queue (256 samples) was full; then the session's
receive thread waited too, the link's 1 s lease expired (``RUST_LOG=zenoh_transport=debug``: ``expired
after 1000 milliseconds``, while the main loop sat in the drain) and what was on its way to the
coordinator was lost, evaluation reports included: the round waited for them for good."""


def run(args: ServiceArgs) -> int:
    cfg, svc = args.config, args.config.service
    pid = args.process_id
    say = log(SERVICE, pid)
    stop = stop_event()
    keys = RunKeys(svc.run_id)
    obs_dim, act_dim, _ = env_dims(cfg)
    shape = run_shape(cfg, obs_dim, act_dim)
    run_dir = args.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    state_path = run_dir / "coordinator_state.json"
    if not (run_dir / "config.yaml").is_file():  # arl run writes it; a coordinator started alone does here
        resolved = to_dict(cfg)
        resolved["service"]["zenoh"]["connect"] = list(args.connect or svc.zenoh.connect)
        atomic_write(run_dir / "config.yaml", lambda f: yaml.safe_dump(resolved, f, sort_keys=False), binary=False)
    eval_env = make_env(cfg.env, render_mode="rgb_array")  # its starts, and the figures
    graph = cell_graph(eval_env)  # the instruments' cell graph, where the task has one (the maze)

    def measure(held: tuple[int, Weights] | None, handovers: list[tuple[float, ...]]) -> dict[str, Any]:
        """The instruments of an evaluation, with the same function as ``arl train``'s (docs/algorithm.md)."""
        assert held is not None
        starts = starts_as_states(list(eval_starts(eval_env)), obs_dim)
        return evaluation_instruments(graph, NumpyValue(held[1].tensors), starts, handovers,
                                      cfg.arl.adversary_horizon, cfg.adversary.gamma)

    drops = DropCounter()
    core = CoordinatorState(cfg, drops, lambda: list(eval_starts(eval_env)), measure, pid,
                            {"pid": os.getpid(), "run_dir": str(run_dir)})
    lock = threading.Lock()  # the core is single-threaded: the loop and the queryables take turns
    if state_path.is_file():
        _truncate_metrics(run_dir / "metrics.jsonl", json.loads(state_path.read_text()).get("metrics_bytes"))
    metrics = (run_dir / "metrics.jsonl").open("a")
    board = Board(run_dir / "tensorboard")
    announcement: dict[str, bytes] = {}  # what the phase queryable answers: the last announcement
    if (run_dir / "hardware_evaluations.json").is_file():
        core.hardware_evals = list(json.loads((run_dir / "hardware_evaluations.json").read_text()))
    if state_path.is_file():
        saved = json.loads(state_path.read_text())
        evals_path = run_dir / "evaluations.json"
        _carry_out(core.resume(saved, json.loads(evals_path.read_text()) if evals_path.is_file() else []),
                   core, say, metrics, board, None, announcement, state_path, run_dir, shape)

    nets = network_shapes(cfg, obs_dim, act_dim)
    reports: queue.Queue[EpisodeReport] = queue.Queue()
    membership: queue.Queue[tuple[zenoh.SampleKind, str]] = queue.Queue()

    if (insecure := svc.security_line()) is not None:
        say(insecure)
    with open_session(svc.zenoh_client(args.connect, SERVICE)) as session:
        def on_report(sample: zenoh.Sample) -> None:
            msg = decode_or_drop(sample.payload.to_bytes(), shape, EpisodeReport, drops)
            if msg is None:
                return
            if keys.actor_of(sample.key_expr) != msg.actor_id:
                drops.add("wrong_sender")
                return
            reports.put(msg)

        def on_learner_status(sample: zenoh.Sample) -> None:
            msg = decode_or_drop(sample.payload.to_bytes(), shape, Status, drops)
            if msg is not None:
                with lock:
                    core.learner_status_received(msg, time.time())

        def on_weights(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            msg = decode_or_drop(data, shape, Weights, drops)
            if msg is None:
                return
            key = keys.weights(msg.role) if msg.net == "policy" else keys.value(msg.role)
            if key != str(sample.key_expr):
                drops.add("wrong_key")
                return
            if not weights_fit(msg, nets):
                drops.add("wrong_shape")  # another architecture: never cached, never served
                return
            with lock:
                core.weights_received(key, data, msg)

        def on_tickets_query(query: zenoh.Query) -> None:
            """An actor asks for its ticket ids, with its secret; it gets them only with the right one."""
            payload = query.payload
            msg = decode_or_drop(payload.to_bytes() if payload is not None else b"", shape, Tickets, drops)
            if msg is None:
                return
            with lock:
                reply = core.tickets_query(str(query.key_expr), msg)
            if reply is not None:
                query.reply(str(query.key_expr), encode(reply, shape.limits))

        def on_alive(sample: zenoh.Sample) -> None:
            membership.put((sample.kind, str(sample.key_expr)))

        def on_phase_query(query: zenoh.Query) -> None:
            held = announcement.get(keys.phase)
            if held is not None:
                query.reply(keys.phase, held)

        def on_weights_query(query: zenoh.Query) -> None:
            with lock:
                held = core.weights.get(str(query.key_expr))
            if held is not None:
                query.reply(str(query.key_expr), held[1])

        def on_status_query(query: zenoh.Query) -> None:
            with lock:
                st = core.status(time.time())
            query.reply(keys.status(SERVICE, pid), encode(st, shape.limits))

        session.declare_subscriber(keys.episodes_sub(), on_report)
        for name in core.learners:
            session.declare_subscriber(keys.status_sub(name), on_learner_status)
        session.declare_subscriber(keys.weights_sub(), on_weights)
        session.declare_subscriber(keys.value("protagonist"), on_weights)
        session.liveliness().declare_subscriber(keys.alive_sub(), on_alive, history=True)
        session.declare_queryable(keys.phase, on_phase_query)
        for key in (keys.weights(PROTAGONIST), keys.weights(ADVERSARY), keys.value(PROTAGONIST)):
            session.declare_queryable(key, on_weights_query)
        session.declare_queryable(keys.status(SERVICE, pid), on_status_query)
        session.declare_queryable(keys.tickets_sub(), on_tickets_query)
        phase_pub = session.declare_publisher(keys.phase, congestion_control=zenoh.CongestionControl.BLOCK)
        token = session.liveliness().declare_token(keys.alive(SERVICE, pid))

        def carry_out(decisions: Decisions) -> None:
            _carry_out(decisions, core, say, metrics, board, phase_pub, announcement, state_path, run_dir, shape)

        with lock:
            carry_out(core.start(time.time()))
        every_flush = Every(1.0)
        exit_code = 0
        try:
            while not stop.is_set():
                with lock:
                    for kind, key in _drain(membership):
                        try:
                            service, process_id = keys.parse_alive(key)
                        except ValueError:
                            drops.add("bad_alive_key")
                            continue
                        joined = kind == zenoh.SampleKind.PUT
                        event = core.member_joined if joined else core.member_left
                        carry_out(event(service, process_id, time.time()))
                    backlog = _work_off(reports, lambda r: carry_out(core.report(r, time.time())), TURN_S)
                    carry_out(core.tick(time.time()))  # (a report that changes the phase announces it at once)
                    code = core.exit_code(time.time())
                    carry_out(core.take())
                if every_flush():
                    metrics.flush()
                if code is not None:
                    exit_code = code
                    break
                if not backlog:
                    time.sleep(TICK_S)
            with lock:
                if core.finished:
                    finish(run_dir, cfg, core.evaluations, asdict(core.totals), core.counts, eval_env, say,
                           core.hardware_evals)
                _persist(state_path, core, metrics)
                carry_out(core.announce(time.time()))  # the last word: done, or where it stopped
        finally:
            metrics.close()
            board.close()
            eval_env.close()
            time.sleep(svc.linger_s)
            token.undeclare()
    return exit_code


def _work_off(q: queue.Queue[Any], handle: Any, budget_s: float) -> bool:
    """``handle`` what ``q`` holds, for at most ``budget_s`` (at least one item): True when some is left."""
    deadline = time.monotonic() + budget_s
    while True:
        try:
            item = q.get_nowait()
        except queue.Empty:
            return False
        handle(item)
        if time.monotonic() >= deadline:
            return not q.empty()


def _drain(q: queue.Queue[Any]) -> list[Any]:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def _carry_out(d: Decisions, core: CoordinatorState, say: Any, metrics: Any, board: Any, phase_pub: Any,
               announcement: dict[str, bytes], state_path: Any, run_dir: Any, shape: Any) -> None:
    """Do what the core decided: log lines, metrics lines, announcements, the evaluation and state files."""
    for text in d.logs:
        say(text)
    for kind, fields in d.metrics:
        metrics.write(json.dumps({"kind": kind, "time": time.time(), **fields}) + "\n")
        board.metric(kind, fields, core.totals.counted, core.learner_status)
    for msg in d.announcements:
        data = encode(msg, shape.limits)
        announcement[core.keys.phase] = data
        if phase_pub is not None:
            phase_pub.put(data)
    if d.evaluation is not None:
        write_json_atomic(run_dir / "evaluations.json", core.evaluations)  # here, not in the state: it grows
    if d.hardware_evaluation:
        write_json_atomic(run_dir / "hardware_evaluations.json", core.hardware_evals)
    if d.persist:
        _persist(state_path, core, metrics)


def _persist(state_path: Any, core: CoordinatorState, metrics: Any) -> None:
    """The state file, and how far ``metrics.jsonl`` went with it: its lines are flushed first, so the state
    never counts an episode whose line a crash lost (seen in the compose chaos test: the coordinator
    SIGKILLed with a second of lines in its buffer)."""
    metrics.flush()
    write_json_atomic(state_path, {**core.snapshot(), "metrics_bytes": os.fstat(metrics.fileno()).st_size},
                      indent=None)


def _truncate_metrics(path: Any, size: Any) -> None:
    """On resume: drop the lines written after the last state file (a crash between the two): they belong
    to what the resumed coordinator does again."""
    if isinstance(size, int) and path.is_file() and path.stat().st_size > size:
        with path.open("r+b") as f:
            f.truncate(size)


def finish(run_dir: Any, cfg: Any, evaluations: list[dict[str, Any]], totals: dict[str, int],
           counts: Counter[str], eval_env: Any, say: Any, hardware_evals: list[dict[str, Any]] | None = None) -> None:
    """The run's results: evaluations, figures of the final evaluation, and the summary."""
    write_json_atomic(run_dir / "evaluations.json", evaluations)
    figures = write_figures(eval_env, evaluations[-1], run_dir) if evaluations else []
    final = evaluations[-1] if evaluations else {}
    summary = {"run_id": cfg.service.run_id, "iterations": cfg.arl.iterations, "counts": dict(counts),
               "episodes": totals, "final_success_rate": final.get("success_rate"),
               "final_mean_return": final.get("mean_return"), "figures": figures, "done": True,
               "provenance": {kind: totals.get(f"counted_{kind}", 0) for kind in ACTOR_KINDS},
               "hardware_eval": _hardware_eval_summary(hardware_evals or [])}
    write_json_atomic(run_dir / "summary.json", summary)
    say(f"done: {totals['counted']} episodes counted ({totals['uncounted']} uncounted), final success "
        f"{final.get('success_rate')}")


def _hardware_eval_summary(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """The hardware actors' evaluation episodes (reset distribution, docs/robot.md), apart from the sim's."""
    n = len(episodes)
    return {"episodes": n,
            "success_rate": sum(e["success"] for e in episodes) / n if n else None,
            "mean_return": sum(e["protagonist_return"] for e in episodes) / n if n else None}


__all__ = ["DONE", "SERVICE", "run"]
