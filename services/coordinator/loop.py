"""The coordinator process: the Zenoh adapter of :class:`services.coordinator.state.CoordinatorState`.

The core (``state.py``) holds the phase clock, membership, tickets, credits, leases, evaluation rounds
and counts, and decides everything; it sees no Zenoh, no thread and no clock. This loop is the wiring:
the Zenoh callbacks decode-or-drop what arrives; episode reports and liveliness changes are queued for
the loop, which ticks every ~20 ms and at once when a report arrives (``receive -> core -> publish``;
a backlog of reports is worked off in turns of at most :data:`TURN_S`, each followed by the tick); the
queryables (phase, weights for late joiners, tickets, status) answer from the core under one lock,
which no turn holds for long. What the core decides is carried out by :meth:`CoordinatorNode.carry_out`:
log lines, ``metrics.jsonl`` (and TensorBoard), announcements on ``phase``, ``evaluations.json``,
``coordinator_state.json``.
:class:`CoordinatorNode` holds the adapter's state and callbacks; :func:`run` declares them on the
session and runs the loop.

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
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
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
from common.service_config import ServiceRunConfig, run_shape
from common.zenoh_session import session_scope
from services.coordinator.board import Board
from services.coordinator.evaluation import Evaluation
from services.coordinator.state import SERVICE, CoordinatorState, Decisions, HardwareEval, Totals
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
    node = CoordinatorNode(args)  # its files and the core, resumed where a state file is
    keys, svc = node.keys, node.svc
    if (insecure := svc.security_line()) is not None:
        node.say(insecure)
    with session_scope(svc.zenoh_client(args.connect, SERVICE)) as session:
        session.declare_subscriber(keys.episodes_sub(), node.on_report)
        for name in node.core.learners:
            session.declare_subscriber(keys.status_sub(name), node.on_learner_status)
        session.declare_subscriber(keys.weights_sub(), node.on_weights)
        session.declare_subscriber(keys.value(PROTAGONIST), node.on_weights)
        session.liveliness().declare_subscriber(keys.alive_sub(), node.on_alive, history=True)
        session.declare_queryable(keys.phase, node.on_phase_query)
        for key in (keys.weights(PROTAGONIST), keys.weights(ADVERSARY), keys.value(PROTAGONIST)):
            session.declare_queryable(key, node.on_weights_query)
        session.declare_queryable(keys.status(SERVICE, node.pid), node.on_status_query)
        session.declare_queryable(keys.tickets_sub(), node.on_tickets_query)
        node.phase_pub = session.declare_publisher(keys.phase, congestion_control=zenoh.CongestionControl.BLOCK)
        token = session.liveliness().declare_token(keys.alive(SERVICE, node.pid))
        node.start()
        exit_code = 0
        try:
            while not node.stop.is_set():
                backlog, code = node.turn()
                if code is not None:
                    exit_code = code
                    break
                if not backlog:  # until the next tick, or a report (its actor waits for the next ticket)
                    node.wake.wait(TICK_S)
                    node.wake.clear()
            node.finish()
        finally:
            node.close()
            time.sleep(svc.linger_s)
            token.undeclare()
    return exit_code


class CoordinatorNode:
    """The adapter's state and callbacks: what arrives is decoded (or dropped) and handed to the core
    (:class:`CoordinatorState`); what the core decides is carried out (:meth:`carry_out`). The Zenoh
    callbacks queue episode reports and liveliness changes for :meth:`turn`; the rest (statuses, weights,
    queries) take the core's lock at once."""

    def __init__(self, args: ServiceArgs) -> None:
        cfg, svc = args.config, args.config.service
        self.cfg, self.svc, self.pid = cfg, svc, args.process_id
        self.say = log(SERVICE, self.pid)
        self.stop = stop_event()
        self.keys = RunKeys(svc.run_id)
        self.obs_dim, act_dim, _ = env_dims(cfg)
        self.shape = run_shape(cfg, self.obs_dim, act_dim)
        self.run_dir = run_dir = args.run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        self.state_path = run_dir / "coordinator_state.json"
        if not (run_dir / "config.yaml").is_file():  # arl run writes it; a coordinator started alone does here
            resolved = to_dict(cfg)
            resolved["service"]["zenoh"]["connect"] = list(args.connect or svc.zenoh.connect)
            atomic_write(run_dir / "config.yaml", lambda f: yaml.safe_dump(resolved, f, sort_keys=False),
                         binary=False)
        self.eval_env = make_env(cfg.env, render_mode="rgb_array")  # its starts, and the figures
        self.graph = cell_graph(self.eval_env)  # the instruments' cell graph, where the task has one (the maze)
        self.drops = DropCounter()
        self.core = core = CoordinatorState(cfg, self.drops, lambda: list(eval_starts(self.eval_env)),
                                            self.measure, self.pid, {"pid": os.getpid(), "run_dir": str(run_dir)})
        self.lock = threading.Lock()  # the core is single-threaded: the loop and the queryables take turns
        if self.state_path.is_file():
            _truncate_metrics(run_dir / "metrics.jsonl", json.loads(self.state_path.read_text()).get("metrics_bytes"))
        self.metrics = (run_dir / "metrics.jsonl").open("a")
        self.state_due: dict[str, Any] | None = None  # the state file to write at the end of the turn
        self.board = Board(run_dir / "tensorboard")
        self.announced: bytes | None = None  # what the phase queryable answers: the last announcement
        self.phase_pub: Any = None  # declared once the session is open; announcements before are only held
        if (run_dir / "hardware_evaluations.json").is_file():
            core.hardware_evals = [HardwareEval.from_json(e) for e in _read_json(run_dir / "hardware_evaluations.json")]
        if self.state_path.is_file():
            evals_path = run_dir / "evaluations.json"
            evaluations = [Evaluation.from_json(e) for e in _read_json(evals_path)] if evals_path.is_file() else []
            self.carry_out(core.resume(json.loads(self.state_path.read_text()), evaluations))
        self.nets = network_shapes(cfg, self.obs_dim, act_dim)
        self.reports: queue.Queue[EpisodeReport] = queue.Queue()
        self.wake = threading.Event()
        """Set by a report: the loop works it off at once, not at its next tick."""
        self.membership: queue.Queue[tuple[zenoh.SampleKind, str]] = queue.Queue()
        self.every_flush = Every(1.0)

    def measure(self, held: tuple[int, Weights] | None, handovers: list[tuple[float, ...]]) -> dict[str, Any]:
        """The instruments of an evaluation, with the same function as ``arl train``'s (docs/algorithm.md)."""
        assert held is not None
        starts = starts_as_states(list(eval_starts(self.eval_env)), self.obs_dim)
        return evaluation_instruments(self.graph, NumpyValue(held[1].tensors), starts, handovers,
                                      self.cfg.arl.adversary_horizon, self.cfg.adversary.gamma)

    # --- the Zenoh callbacks ---------------------------------------------------------------------------------

    def on_report(self, sample: zenoh.Sample) -> None:
        msg = decode_or_drop(sample.payload.to_bytes(), self.shape, EpisodeReport, self.drops)
        if msg is None:
            return
        if self.keys.actor_of(sample.key_expr) != msg.actor_id:
            self.drops.add("wrong_sender")
            return
        self.reports.put(msg)
        self.wake.set()

    def on_learner_status(self, sample: zenoh.Sample) -> None:
        msg = decode_or_drop(sample.payload.to_bytes(), self.shape, Status, self.drops)
        if msg is not None:
            with self.lock:
                self.core.learner_status_received(msg, time.time())

    def on_weights(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        msg = decode_or_drop(data, self.shape, Weights, self.drops)
        if msg is None:
            return
        key = self.keys.weights(msg.role) if msg.net == "policy" else self.keys.value(msg.role)
        if key != str(sample.key_expr):
            self.drops.add("wrong_key")
            return
        if not weights_fit(msg, self.nets):
            self.drops.add("wrong_shape")  # another architecture: never cached, never served
            return
        with self.lock:
            self.core.weights_received(key, data, msg)

    def on_tickets_query(self, query: zenoh.Query) -> None:
        """An actor asks for its ticket ids, with its secret; it gets them only with the right one."""
        payload = query.payload
        msg = decode_or_drop(payload.to_bytes() if payload is not None else b"", self.shape, Tickets, self.drops)
        if msg is None:
            return
        with self.lock:
            reply = self.core.tickets_query(str(query.key_expr), msg)
        if reply is not None:
            query.reply(str(query.key_expr), encode(reply, self.shape.limits))

    def on_alive(self, sample: zenoh.Sample) -> None:
        self.membership.put((sample.kind, str(sample.key_expr)))

    def on_phase_query(self, query: zenoh.Query) -> None:
        held = self.announced
        if held is not None:
            query.reply(self.keys.phase, held)

    def on_weights_query(self, query: zenoh.Query) -> None:
        with self.lock:
            held = self.core.weights.get(str(query.key_expr))
        if held is not None:
            query.reply(str(query.key_expr), held[1])

    def on_status_query(self, query: zenoh.Query) -> None:
        with self.lock:
            st = self.core.status(time.time())
        query.reply(self.keys.status(SERVICE, self.pid), encode(st, self.shape.limits))

    # --- the loop --------------------------------------------------------------------------------------------

    def start(self) -> None:
        with self.lock:
            self.carry_out(self.core.start(time.time()))
        self.write_state()

    def turn(self) -> tuple[bool, int | None]:
        """Membership changes, a turn of queued reports (at most :data:`TURN_S`), the tick: whether reports
        are still queued (then no sleep), and the exit code once the run is over (None before)."""
        core = self.core
        with self.lock:
            for kind, key in _drain(self.membership):
                try:
                    service, process_id = self.keys.parse_alive(key)
                except ValueError:
                    self.drops.add("bad_alive_key")
                    continue
                joined = kind == zenoh.SampleKind.PUT
                event = core.member_joined if joined else core.member_left
                self.carry_out(event(service, process_id, time.time()))
            backlog = _work_off(self.reports, lambda r: self.carry_out(core.report(r, time.time())), TURN_S)
            self.carry_out(core.tick(time.time()))  # (a report that changes the phase announces it at once)
            code = core.exit_code(time.time())
            self.carry_out(core.take())
        self.write_state()
        if self.every_flush():
            self.metrics.flush()
        return backlog, code

    def finish(self) -> None:
        """The run's results once it is over, the state file, and the last word: done, or where it stopped."""
        core = self.core
        with self.lock:
            if core.finished:
                finish(self.run_dir, self.cfg, core.evaluations, core.totals, core.counts, self.eval_env, self.say,
                       core.hardware_evals)
            self.persist()
            self.carry_out(core.announce(time.time()))
        self.write_state()

    def close(self) -> None:
        self.metrics.close()
        self.board.close()
        self.eval_env.close()

    def carry_out(self, d: Decisions) -> None:
        """Do what the core decided: log lines, metrics lines, announcements, the evaluation and state files."""
        core = self.core
        for text in d.logs:
            self.say(text)
        for kind, fields in d.metrics:
            self.metrics.write(json.dumps({"kind": kind, "time": time.time(), **fields}) + "\n")
            self.board.metric(kind, fields, core.totals.counted, core.learner_status)
        for msg in d.announcements:
            self.announced = data = encode(msg, self.shape.limits)
            if self.phase_pub is not None:
                self.phase_pub.put(data)
        if d.evaluation is not None:  # here, not in the state: it grows
            write_json_atomic(self.run_dir / "evaluations.json", [e.to_json() for e in core.evaluations])
        if d.hardware_evaluation:
            write_json_atomic(self.run_dir / "hardware_evaluations.json", [e.to_json() for e in core.hardware_evals])
        if d.persist:  # written once the lock is released (write_state): the fsync holds no query up
            self.persist()

    def persist(self) -> None:
        """Take the state to write (under the lock); :meth:`write_state` writes it."""
        self.state_due = _state_record(self.core, self.metrics)

    def write_state(self) -> None:
        """The newest state the core asked to persist, if any: by the loop's thread, outside the lock (its
        fsync, ~3.6 ms, had held every ticket query behind it, on each episode's path to the next)."""
        due, self.state_due = self.state_due, None
        if due is not None:
            write_json_atomic(self.state_path, due, indent=None)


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


def _state_record(core: CoordinatorState, metrics: Any) -> dict[str, Any]:
    """What the state file holds now, and how far ``metrics.jsonl`` went with it: its lines are flushed
    first, so the state never counts an episode whose line a crash lost (seen in the compose chaos test:
    the coordinator SIGKILLed with a second of lines in its buffer)."""
    metrics.flush()
    return {**core.snapshot(), "metrics_bytes": os.fstat(metrics.fileno()).st_size}


def _truncate_metrics(path: Any, size: Any) -> None:
    """On resume: drop the lines written after the last state file (a crash between the two): they belong
    to what the resumed coordinator does again."""
    if isinstance(size, int) and path.is_file() and path.stat().st_size > size:
        with path.open("r+b") as f:
            f.truncate(size)


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text())


def finish(run_dir: Path, cfg: ServiceRunConfig, evaluations: list[Evaluation], totals: Totals, counts: Counter[str],
           eval_env: Any, say: Callable[[str], None], hardware_evals: list[HardwareEval] | None = None) -> None:
    """The run's results: evaluations, figures of the final evaluation, and the summary."""
    write_json_atomic(run_dir / "evaluations.json", [e.to_json() for e in evaluations])
    final = evaluations[-1] if evaluations else None
    figures = write_figures(eval_env, final.to_json(), run_dir) if final is not None else []
    success = final.success_rate if final is not None else None
    summary = {"run_id": cfg.service.run_id, "iterations": cfg.arl.iterations, "counts": dict(counts),
               "episodes": asdict(totals), "final_success_rate": success,
               "final_mean_return": final.mean_return if final is not None else None, "figures": figures,
               "done": True, "provenance": {kind: getattr(totals, f"counted_{kind}") for kind in ACTOR_KINDS},
               "hardware_eval": _hardware_eval_summary(hardware_evals or [])}
    write_json_atomic(run_dir / "summary.json", summary)
    say(f"done: {totals.counted} episodes counted ({totals.uncounted} uncounted), final success {success}")


def _hardware_eval_summary(episodes: list[HardwareEval]) -> dict[str, Any]:
    """The hardware actors' evaluation episodes (reset distribution, docs/robot.md), apart from the sim's:
    ``summary.json``'s ``hardware_eval``."""
    n = len(episodes)
    return {"episodes": n,
            "success_rate": sum(e.success for e in episodes) / n if n else None,
            "mean_return": sum(e.protagonist_return for e in episodes) / n if n else None}


__all__ = ["DONE", "SERVICE", "CoordinatorNode", "run"]
