"""The coordinator: the phase clock, flow control, membership, weights for late joiners, evaluation, metrics.

One loop (:func:`run`), ticking every ~20 ms; the Zenoh callbacks only decode-or-drop and hand off.

- **Phase clock** (:class:`common.arl.schedule.PhaseClock`): each episode report counts once, in the
  (iteration, phase) its first step was taken in; episodes of a phase that is already over are received
  but not counted. A report is sent only after its episode is over, so an actor that dies mid-episode
  loses exactly that episode and nothing is counted twice (reports are also de-duplicated by
  ``(actor_id, episode_id)``).
- **Announcements**: at every phase change and every ``status_every_s``: iteration, phase, quota,
  counted, the current versions (of the weights the coordinator holds), and the credits.
- **Episode admission** (tickets, docs/protocol.md section 8): the live actors together never hold more
  tickets than the phase still needs (``quota - counted``), at most ``envs_per_actor`` unfinished each,
  so a phase runs exactly its quota whatever the number of actors; the tickets of an actor that leaves
  go to the others.
- **Flow control** (credits, see docs/protocol.md section 8): the actors together may be at most
  ``max_lag_steps`` training steps ahead of what the learners have ingested and paid the updates for
  (``ingested - backlog`` in their status). New allowance is shared evenly among the live actors;
  credits of actors that died are written off, so the pool never leaks.
- **Weights for everyone**: it keeps the newest policy of each role and ``V_P`` (raw bytes, as
  published) and answers ``get`` on their keys, and on the phase key, for processes that join late.
- **Membership** by liveliness tokens (a subscriber with history): joins and departures are logged and
  an actor that goes is removed from the credits.
- **Evaluation** of the protagonist on the test distribution, run by the actors
  (:mod:`services.coordinator.evaluation`): after every ``eval.every_iterations`` iterations and at the
  end, the phase ``"evaluation"`` (nobody learns); once the protagonist learner has handed over its
  version, the ``eval_starts()`` are shared among the live actors, which run them deterministically and
  report them (never training data); then the clock's next phase is announced.
- **Files**: ``metrics.jsonl``, ``coordinator_state.json`` (the clock, counts and seq, written
  atomically at every count so a restart resumes: small, compact), ``evaluations.json`` (at every
  evaluation), figures, ``summary.json``.
"""

from __future__ import annotations

import hmac
import json
import os
import queue
import secrets
import threading
import time
from collections import Counter
from typing import Any

import yaml
import zenoh

from common.arl.evaluate import write_figures
from common.arl.instruments import cell_graph, evaluation_instruments, starts_as_states
from common.arl.schedule import ADVERSARY, DONE, PROTAGONIST, PhaseClock
from common.atomic import atomic_write
from common.config import to_dict
from common.envs.factory import make_env
from common.envs.starts import eval_starts
from common.keys import RunKeys
from common.messages import (
    DropCounter,
    EpisodeReport,
    Phase,
    PhaseAnnouncement,
    Status,
    Tickets,
    Weights,
    decode_or_drop,
    encode,
)
from common.sac.numpy_policy import NumpyValue
from common.service_config import run_shape
from common.zenoh_session import open_session
from services.coordinator.board import Board
from services.coordinator.evaluation import EVALUATION, EvalRound
from services.guard import network_shapes, weights_fit
from services.runtime import Every, ServiceArgs, env_dims, log, stop_event, write_json_atomic

SERVICE = "coordinator"
TICK_S = 0.02
HANDOVER_TIMEOUT_S = 15.0
"""Longest wait for a learner's final version before evaluating with what is there."""
EXIT_TIMEOUT_S = 60.0
"""Longest wait, once done, for learners and actors to leave."""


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
    learners = ["learner_protagonist"] + (["learner_adversary"] if cfg.arl.adversary == "sac" else [])

    # --- the clock and counts, resumed if this run was started before ---------------------------------
    arl = cfg.arl
    clock = PhaseClock(arl.adversary_episodes, arl.protagonist_episodes, arl.iterations)
    counts: Counter[str] = Counter()  # "iteration/phase" -> episodes counted
    totals = {"received": 0, "counted": 0, "uncounted": 0, "duplicates": 0, "steps": 0,
              "adversary_steps": 0, "adversary_decisions": 0, "eval_episodes": 0, "eval_ignored": 0}
    seq = 0
    evaluations: list[dict[str, Any]] = []
    # Tickets of the current (iteration, phase): issued to each actor, and its episodes counted.
    issued: dict[str, int] = {}
    reported: Counter[str] = Counter()
    # The ids of the unfinished tickets of each actor (62 random bits each: an episode counts only with
    # one of its own actor's), and the secret each actor bound its id with (its first tickets query).
    ticket_ids: dict[str, list[int]] = {}
    voided: Counter[str] = Counter()  # tickets of the current phase given up after a liveliness flap
    ticket_history: dict[str, set[int]] = {}  # every ticket id each actor was given in this process's life
    bound: dict[str, str] = {}
    bound_lock = threading.Lock()
    ticket_view: dict[str, Any] = {"now": (0, "adversary", {})}  # what the queryable answers (swapped whole)
    eval_env = make_env(cfg.env, render_mode="rgb_array")  # its starts, and the figures
    graph = cell_graph(eval_env)  # the instruments' cell graph, where the task has one (the maze)
    handovers: list[tuple[float, ...]] = []  # of the counted training episodes since the last evaluation
    eval_rounds = 0
    active: EvalRound | None = None  # the evaluation round being run, if any
    if state_path.is_file():
        saved = json.loads(state_path.read_text())
        for name in ("iteration", "phase", "episodes_in_phase"):
            setattr(clock, name, saved["clock"][name])
        counts.update(saved["counts"])
        totals.update(saved["totals"])
        seq = int(saved["seq"]) + 1
        if (run_dir / "evaluations.json").is_file():
            evaluations = list(json.loads((run_dir / "evaluations.json").read_text()))
        # Tickets out when it stopped are void: their episodes may never come (arl run restarts every
        # process, under the same ids); one that does come is counted if the phase still needs it.
        reported.update(saved.get("tickets", {}).get("reported", {}))
        issued.update(reported)
        eval_rounds = int(saved.get("eval", {}).get("rounds", 0))
        was = saved.get("eval", {}).get("active")
        if was is not None:  # a round cut short: run it again, from scratch
            active = EvalRound(int(was["number"]), int(was["iteration"]), bool(was["final"]), eval_starts(eval_env))
        say(f"resumed: iteration {clock.iteration}, phase {clock.phase}, {totals['counted']} episodes counted")

    def persist() -> None:
        write_json_atomic(state_path, {
            "clock": {"iteration": clock.iteration, "phase": clock.phase,
                      "episodes_in_phase": clock.episodes_in_phase},
            "counts": dict(counts), "totals": totals, "seq": seq,
            "tickets": {"issued": issued, "reported": dict(reported)},
            "eval": {"rounds": eval_rounds, "active": None if active is None else {
                "number": active.number, "iteration": active.iteration, "final": active.final}}}, indent=None)

    drops = DropCounter()
    nets = network_shapes(cfg, obs_dim, act_dim)
    reports: queue.Queue[EpisodeReport] = queue.Queue()
    membership: queue.Queue[tuple[zenoh.SampleKind, str]] = queue.Queue()
    learner_status: dict[str, Status] = {}  # written by a subscriber thread: iterate over list() copies
    weights: dict[str, tuple[int, bytes, Weights]] = {}  # key -> (version, raw bytes, decoded)
    announcement: dict[str, bytes] = {}
    live: dict[str, set[str]] = {}  # service -> process ids
    credits: dict[str, int] = {}  # live, admitted actors
    credits_dead = 0  # credit granted to actors that are gone
    written_off = 0  # credit of gone actors that they never used
    gone: dict[str, tuple[int, int]] = {}  # actors that left: (credit granted, of it written off)
    last_report_steps: dict[str, int] = {}
    seen: set[tuple[str, int]] = set()
    last_eval: dict[str, Any] = evaluations[-1] if evaluations else {}

    def outstanding(actor: str) -> int:
        return max(0, issued.get(actor, 0) - reported[actor] - voided[actor])

    def issue_tickets() -> bool:
        """Hand out what the phase still needs to the live actors, fewest unfinished first; True if any."""
        if svc.free_running or clock.done or not credits or active is not None:
            return False
        free = clock.quota - clock.episodes_in_phase - sum(outstanding(a) for a in credits)
        given = False
        while free > 0:
            open_ = [a for a in credits if outstanding(a) < svc.envs_per_actor]
            if not open_:
                break
            actor = min(open_, key=lambda a: (outstanding(a), issued.get(a, 0), a))
            issued[actor] = issued.get(actor, 0) + 1
            ticket_id = secrets.randbits(62)
            ticket_ids.setdefault(actor, []).append(ticket_id)
            ticket_history.setdefault(actor, set()).add(ticket_id)
            free -= 1
            given = True
        return given

    metrics = (run_dir / "metrics.jsonl").open("a")
    board = Board(run_dir / "tensorboard")
    this_phase: dict[str, list[Any]] = {"adversary_return": [], "success": []}  # counted episodes, for the board

    def metric(kind: str, **fields: Any) -> None:
        metrics.write(json.dumps({"kind": kind, "time": time.time(), **fields}) + "\n")
        if kind in ("eval", "progress"):
            board.scalars(kind, fields, totals["counted"])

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
                learner_status[msg.service] = msg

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
            held = weights.get(key)
            if held is None or msg.version > held[0]:
                weights[key] = (msg.version, data, msg)

        def on_tickets_query(query: zenoh.Query) -> None:
            """An actor asks for its ticket ids, with its secret; it gets them only with the right one."""
            payload = query.payload
            msg = decode_or_drop(payload.to_bytes() if payload is not None else b"", shape, Tickets, drops)
            if msg is None:
                return
            key = str(query.key_expr)
            if key != keys.tickets(msg.actor_id) or not msg.secret:
                drops.add("wrong_sender")
                return
            with bound_lock:
                secret = bound.setdefault(msg.actor_id, msg.secret)  # the first one binds the id
            if not hmac.compare_digest(secret, msg.secret):
                drops.add("wrong_secret")
                return
            iteration, phase, ids = ticket_view["now"]
            query.reply(key, encode(Tickets(run_id=svc.run_id, actor_id=msg.actor_id, secret="", iteration=iteration,
                                            phase=phase, ids=ids.get(msg.actor_id, ())), shape.limits))

        def on_alive(sample: zenoh.Sample) -> None:
            membership.put((sample.kind, str(sample.key_expr)))

        def reply_with(key: str, source: dict[str, Any], pick: Any) -> Any:
            def answer(query: zenoh.Query) -> None:
                held = source.get(key)
                if held is not None:
                    query.reply(key, pick(held))
            return answer

        def status() -> Status:
            p = learner_status.get("learner_protagonist")
            a = learner_status.get("learner_adversary")
            return Status(
                run_id=svc.run_id, service=SERVICE, process_id=pid, time=time.time(),
                counters={"iteration": clock.iteration, "episodes_in_phase": clock.episodes_in_phase,
                          "quota": clock.quota, "seq": seq, **{f"episodes_{k}": v for k, v in totals.items()},
                          "actors": len(live.get("actor", ())), "transitions_per_s": transitions_per_s(),
                          "tickets_out": sum(outstanding(a) for a in list(credits)),
                          "updates_per_s": updates_per_s(), "credit_pool": sum(list(credits.values())),
                          "staleness_mean": _counter(p, "staleness_mean") if clock.phase != ADVERSARY
                          else _counter(a, "staleness_mean")},
                dropped=drops.snapshot(),
                info={"pid": os.getpid(), "phase": EVALUATION if active else clock.phase, "iterations": arl.iterations,
                      "counts": dict(counts), "versions": versions(),
                      "members": {s: sorted(ids) for s, ids in list(live.items())},
                      "learners": {name: {"updates": _counter(st, "updates"), "ingested": _counter(st, "ingested"),
                                          "backlog": _counter(st, "backlog"), "dropped": dict(st.dropped)}
                                   for name, st in list(learner_status.items())},
                      "last_eval": {k: v for k, v in last_eval.items() if k != "per_start"} or None,
                      "run_dir": str(run_dir)})

        def on_status_query(query: zenoh.Query) -> None:
            query.reply(keys.status(SERVICE, pid), encode(status(), shape.limits))

        session.declare_subscriber(keys.episodes_sub(), on_report)
        for name in learners:
            session.declare_subscriber(keys.status_sub(name), on_learner_status)
        session.declare_subscriber(keys.weights_sub(), on_weights)
        session.declare_subscriber(keys.value("protagonist"), on_weights)
        session.liveliness().declare_subscriber(keys.alive_sub(), on_alive, history=True)
        session.declare_queryable(keys.phase, reply_with(keys.phase, announcement, lambda b: b))
        for key in (keys.weights(PROTAGONIST), keys.weights(ADVERSARY), keys.value(PROTAGONIST)):
            session.declare_queryable(key, reply_with(key, weights, lambda held: held[1]))
        session.declare_queryable(keys.status(SERVICE, pid), on_status_query)
        session.declare_queryable(keys.tickets_sub(), on_tickets_query)
        phase_pub = session.declare_publisher(keys.phase, congestion_control=zenoh.CongestionControl.BLOCK)
        token = session.liveliness().declare_token(keys.alive(SERVICE, pid))

        def versions() -> dict[str, int]:
            def v(key: str) -> int:
                return weights[key][0] if key in weights else 0
            return {"adversary": v(keys.weights(ADVERSARY)), "protagonist": v(keys.weights(PROTAGONIST)),
                    "value": v(keys.value(PROTAGONIST))}

        def transitions_per_s() -> float:
            return sum(_counter(st, "ingest_per_s") for st in list(learner_status.values()))

        def updates_per_s() -> float:
            return sum(_counter(st, "updates_per_s") for st in list(learner_status.values()))

        def announce() -> None:
            nonlocal seq
            # First what the tickets queryable answers: an actor asks as soon as it sees its tickets.
            ticket_view["now"] = (min(clock.iteration, arl.iterations - 1), clock.phase if not clock.done else "done",
                                  {a: tuple(ids) for a, ids in ticket_ids.items() if ids})
            v = versions()
            phase: Phase
            if active is not None:
                phase, iteration = "evaluation", active.iteration
                quota, counted = len(active.starts), len(active.results)
            else:
                phase, quota, counted = clock.phase, clock.quota, clock.episodes_in_phase
                iteration = min(clock.iteration, arl.iterations - 1) if clock.done else clock.iteration
            msg = PhaseAnnouncement(
                run_id=svc.run_id, seq=seq, iteration=iteration, iterations=arl.iterations, phase=phase,
                quota=quota, counted=counted, adversary_version=v["adversary"],
                protagonist_version=v["protagonist"], value_version=v["value"],
                credits=None if svc.free_running else dict(credits),
                tickets=None if svc.free_running else dict(issued),
                eval_round=active.number if active else eval_rounds,
                eval_version=(active.version or 0) if active else int(last_eval.get("protagonist_version") or 0),
                eval_starts=active.announced() if active else None)
            data = encode(msg, shape.limits)
            announcement[keys.phase] = data
            phase_pub.put(data)
            seq += 1

        def learners_ready() -> bool:
            return all(live.get(name) for name in learners) and all(name in learner_status for name in learners)

        def grant() -> bool:
            """Share new allowance among the actors that hold tickets: total credit <= what the learners
            finished + lag. An actor without an unfinished ticket takes no training step, so the credit it
            has not used goes back to the pool (else it could hold what the actor with the last ticket of
            a phase needs: seen, a run that stalled for good)."""
            if svc.free_running or not credits or not learners_ready():
                return False
            changed = False
            for actor in credits:
                steps = last_report_steps.get(actor, 0)
                if outstanding(actor) == 0 and credits[actor] > steps:
                    credits[actor] = steps  # idle: what it took is all reported (a credit may go down)
                    changed = True
            holders = [a for a in credits if outstanding(a) > 0]
            done_steps = 0.0
            for name in learners:
                st = learner_status[name]
                done_steps += _counter(st, "ingested") - _counter(st, "backlog")
            if "learner_adversary" not in learners:  # a random adversary's steps are not sent anywhere
                done_steps += totals["adversary_decisions"]  # an actor's credit counts policy decisions
            pool = int(done_steps) + svc.max_lag_steps + written_off - credits_dead - sum(credits.values())
            if not holders:
                return changed
            share = pool // len(holders)
            if share < max(1, svc.max_lag_steps // (8 * len(holders))):
                return changed
            for actor in holders:
                credits[actor] += share
            return True

        def handle_membership() -> None:
            nonlocal credits_dead, written_off
            while True:
                try:
                    kind, key = membership.get_nowait()
                except queue.Empty:
                    return
                try:
                    service, process_id = keys.parse_alive(key)
                except ValueError:
                    drops.add("bad_alive_key")
                    continue
                if kind == zenoh.SampleKind.PUT:
                    live.setdefault(service, set()).add(process_id)
                    if service == "actor" and process_id in gone:
                        # Back after a liveliness flap (its session reconnected; seen when a starved
                        # machine let a lease run out): the same process, whose step count went on. Undo
                        # the write-off, or its credit would restart below its steps and stall it for good.
                        granted, unused = gone.pop(process_id)
                        credits[process_id] = granted
                        credits_dead -= granted
                        written_off -= unused
                        # Its unfinished tickets are given up: a report it put while its link was down is
                        # lost for good, and the phase would wait for it forever (seen: a router restart).
                        # One that does arrive is received, not counted; the phase runs a replacement.
                        voided[process_id] += outstanding(process_id)
                        ticket_ids.pop(process_id, None)
                    elif service == "actor" and process_id not in credits:
                        credits[process_id] = 0
                    say(f"joined: {service} {process_id}")
                    metric("membership", event="join", service=service, process_id=process_id)
                else:
                    live.get(service, set()).discard(process_id)
                    if service == "actor" and process_id in credits:
                        granted = credits.pop(process_id)
                        unused = max(0, granted - last_report_steps.get(process_id, 0))
                        gone[process_id] = (granted, unused)
                        credits_dead += granted
                        written_off += unused
                    say(f"left: {service} {process_id}")
                    metric("membership", event="leave", service=service, process_id=process_id)
                    if service in learners and not live.get(service):
                        learner_status.pop(service, None)  # its last status is not current any more

        def handle_reports() -> bool:
            """Count what arrived; True when the phase changed."""
            changed = False
            while True:
                try:
                    r = reports.get_nowait()
                except queue.Empty:
                    return changed
                if r.actor_id not in credits and r.actor_id not in gone:
                    drops.add("not_admitted")  # no actor of this run (never seen alive): nothing it says counts
                    continue
                if (r.actor_id, r.episode_id) in seen:
                    totals["duplicates"] += 1
                    continue
                if r.is_eval and active is not None and r.start_index not in active.owed.get(r.actor_id, ()):
                    drops.add("not_owed")  # an evaluation start this actor was not given
                    continue
                if (not r.is_eval and not svc.free_running
                        and r.episode_id not in ticket_history.get(r.actor_id, ())):
                    drops.add("no_ticket")  # a training episode runs on a ticket id given to that very actor
                    continue
                seen.add((r.actor_id, r.episode_id))
                last_report_steps[r.actor_id] = max(last_report_steps.get(r.actor_id, 0), r.actor_steps)
                if r.is_eval:
                    totals["eval_episodes"] += 1
                    if active is not None and active.record(r):
                        metric("eval_episode", actor_id=r.actor_id, episode_id=r.episode_id, round=active.number,
                               start_index=r.start_index, protagonist_return=r.protagonist_return,
                               success=r.success, protagonist_steps=r.protagonist_steps,
                               protagonist_version=r.protagonist_version)
                    else:
                        totals["eval_ignored"] += 1
                    continue
                totals["received"] += 1
                totals["steps"] += r.adversary_steps + r.protagonist_steps
                totals["adversary_steps"] += r.adversary_steps
                totals["adversary_decisions"] += -(-r.adversary_steps // arl.adversary_action_repeat)
                counted = (not r.is_eval and not clock.done and r.iteration == clock.iteration
                           and r.phase == clock.phase)
                if counted and not svc.free_running:
                    mine = ticket_ids.get(r.actor_id, [])
                    counted = r.episode_id in mine  # one of this phase's, not yet counted
                    if counted:
                        mine.remove(r.episode_id)
                if counted:
                    counts[f"{r.iteration}/{r.phase}"] += 1
                    totals["counted"] += 1
                    reported[r.actor_id] += 1
                else:
                    totals["uncounted"] += 1
                metric("episode", actor_id=r.actor_id, episode_id=r.episode_id, iteration=r.iteration,
                       phase=r.phase, counted=counted, protagonist_return=r.protagonist_return,
                       adversary_return=r.adversary_return, success=r.success,
                       adversary_steps=r.adversary_steps, protagonist_steps=r.protagonist_steps,
                       adversary_version=r.adversary_version, protagonist_version=r.protagonist_version,
                       handover=list(r.handover))
                if counted:
                    handovers.append(r.handover)
                    if r.adversary_steps:
                        this_phase["adversary_return"].append(r.adversary_return)
                    this_phase["success"].append(r.success)
                if counted and clock.record(r.iteration, r.phase):
                    changed = True
                    issued.clear()  # tickets are per (iteration, phase)
                    reported.clear()
                    ticket_ids.clear()
                    voided.clear()
                    ended = f"{r.iteration}/{r.phase}"
                    board.phase(r.phase, this_phase["adversary_return"], this_phase["success"], totals["counted"])
                    this_phase["adversary_return"].clear()
                    this_phase["success"].clear()
                    metric("phase", iteration=clock.iteration, phase=clock.phase, versions=versions(),
                           ended=ended, ended_episodes=counts[ended])
                    say(f"phase -> iteration {clock.iteration}, {clock.phase}; {ended} ended with "
                        f"{counts[ended]} episodes")
                    if clock.done or (clock.phase == ADVERSARY or arl.adversary_episodes == 0):
                        open_eval()
                    issue_tickets()  # none while evaluating
                    announce()  # at once: actors tag their next steps with the new phase
                persist()

        opened = {"since": 0.0, "after_time": 0.0}

        def open_eval(force: bool = False) -> None:
            """Open a round after every ``eval.every_iterations`` iterations, and at the end."""
            nonlocal active, eval_rounds
            every = cfg.eval.every_iterations
            if force or clock.done or (every and clock.iteration % every == 0):
                eval_rounds += 1
                active = EvalRound(eval_rounds, clock.iteration, clock.done, eval_starts(eval_env))
                opened.update(since=time.monotonic(), after_time=time.time())

        def instruments() -> dict[str, Any]:
            """The evaluation's instruments from the ``V_P`` held (docs/algorithm.md): the same function as
            ``arl train``'s, and each learner's alpha and entropy from its last status; the adversary's own
            ``V_A`` is not sent to the coordinator, so it is not here."""
            held = weights.get(keys.value(PROTAGONIST))
            if held is None:
                handovers.clear()
                return {}
            value = NumpyValue(held[2].tensors)
            starts = starts_as_states(list(eval_starts(eval_env)), obs_dim)
            out = evaluation_instruments(graph, value, starts, list(handovers), arl.adversary_horizon,
                                         cfg.adversary.gamma)
            out["value_version"] = held[0]
            for name in learners:  # each learner's last entropy weight and entropy, from its status
                st = learner_status.get(name)
                losses = st.info.get("losses", {}) if st is not None else {}
                role = name.removeprefix("learner_")
                for key in ("alpha", "entropy"):
                    if isinstance(losses.get(key), (int, float)):
                        out[f"{role}/{key}"] = float(losses[key])
            handovers.clear()
            return out

        def handed_over(since_wall: float) -> bool:
            """The protagonist learner owes nothing and the coordinator holds the version it reports."""
            st = learner_status.get("learner_protagonist")
            if st is None:
                return not live.get("learner_protagonist")  # gone: what we hold is final
            return (st.time > since_wall and _counter(st, "backlog") < 1
                    and versions()["protagonist"] >= _counter(st, "version"))

        def run_eval() -> None:
            """Fix the round's version once handed over, keep its starts shared out, close it when complete."""
            nonlocal active, last_eval
            if active is None:
                return
            changed = False
            if active.version is None:
                waited = time.monotonic() - opened["since"]
                if not (handed_over(opened["after_time"]) or waited > HANDOVER_TIMEOUT_S):
                    return
                if keys.weights(PROTAGONIST) not in weights:
                    return
                active.version = weights[keys.weights(PROTAGONIST)][0]
                changed = True
            changed |= active.assign(sorted(credits))
            if active.complete:
                ev = active.summary()
                ev["time"] = time.time()
                ev["episode"] = totals["counted"]  # exact: nobody trains while a round runs
                ev["instruments"] = instruments()
                evaluations.append(ev)
                write_json_atomic(run_dir / "evaluations.json", evaluations)  # here, not in the state: it grows
                last_eval = ev
                metric("eval", **{k: v for k, v in ev.items() if k not in ("per_start", "kind")})
                say(f"eval after iteration {ev['iteration']}: success {ev['success_rate']:.2f}, "
                    f"return {ev['mean_return']:+.3f} (protagonist v{ev['protagonist_version']}, "
                    f"by {len(ev['actors'])} actors)")
                active = None
                persist()
                issue_tickets()
                changed = True
            if changed:
                announce()

        say(f"ready: {arl.iterations} iterations of {arl.adversary_episodes} + {arl.protagonist_episodes} episodes")
        if clock.done and not evaluations and active is None:
            open_eval(force=True)
        announce()
        every_announce = Every(svc.status_every_s)
        every_progress = Every(1.0)
        every_flush = Every(1.0)
        done_since: float | None = None
        exit_code = 0
        try:
            while not stop.is_set():
                handle_membership()
                handle_reports()  # announces a phase change at once
                if grant() | issue_tickets() or every_announce():
                    announce()
                run_eval()
                if every_progress():
                    board.learners(dict(learner_status), totals["counted"])
                    metric("progress", iteration=clock.iteration, phase=EVALUATION if active else clock.phase,
                           episodes_in_phase=clock.episodes_in_phase, transitions_per_s=transitions_per_s(),
                           updates_per_s=updates_per_s(), actors=len(live.get("actor", ())),
                           versions=versions(), learners={n: dict(s.counters) for n, s in list(learner_status.items())})
                if every_flush():
                    metrics.flush()
                if clock.done and active is None:
                    done_since = done_since or time.monotonic()
                    others = [s for s, ids in list(live.items()) if ids and s != SERVICE]
                    if not others:
                        break
                    if time.monotonic() - done_since > EXIT_TIMEOUT_S + 5:
                        say(f"still there after the run ended: {others}; exiting anyway")
                        exit_code = 1
                        break
                time.sleep(TICK_S)
            if clock.done and active is None:
                finish(run_dir, cfg, evaluations, totals, counts, eval_env, say)
            persist()
            announce()
        finally:
            metrics.close()
            board.close()
            eval_env.close()
            time.sleep(svc.linger_s)
            token.undeclare()
    return exit_code


def finish(run_dir: Any, cfg: Any, evaluations: list[dict[str, Any]], totals: dict[str, int],
           counts: Counter[str], eval_env: Any, say: Any) -> None:
    """The run's results: evaluations, figures of the final evaluation, and the summary."""
    write_json_atomic(run_dir / "evaluations.json", evaluations)
    figures = write_figures(eval_env, evaluations[-1], run_dir) if evaluations else []
    final = evaluations[-1] if evaluations else {}
    summary = {"run_id": cfg.service.run_id, "iterations": cfg.arl.iterations, "counts": dict(counts),
               "episodes": totals, "final_success_rate": final.get("success_rate"),
               "final_mean_return": final.get("mean_return"), "figures": figures, "done": True}
    write_json_atomic(run_dir / "summary.json", summary)
    say(f"done: {totals['counted']} episodes counted ({totals['uncounted']} uncounted), final success "
        f"{final.get('success_rate')}")


def _counter(st: Status | None, name: str) -> float:
    if st is None:
        return 0.0
    return float(st.counters.get(name, 0))


__all__ = ["DONE", "SERVICE", "run"]
