"""One role's learner process (``services.learner_protagonist`` / ``services.learner_adversary``).

It owns one SAC agent and its replay buffer. The Zenoh callbacks only decode-or-drop and hand off to a
queue; everything else happens in :func:`run`'s loop, which reads top to bottom:

1. ingest every queued batch into the replay buffer (every transition, of every phase);
2. each transition that was collected in this role's phase (its ``phase`` tag) owes
   ``updates_per_step`` gradient steps once the buffer holds ``learning_starts`` -- the same rule as
   :class:`common.arl.learner.RoleLearner`, so the updates-per-transition ratio is a setting and does
   not depend on how many actors send; pay what is owed, a few updates at a time between ingests;
3. publish the policy (and, for the protagonist, ``V_P``) every ``weights_every_updates`` updates, and
   once more when nothing is owed any more and the phase is over: the hand-over of the final version;
4. publish the status (counters the coordinator's flow control reads: ``ingested``, ``backlog``) and
   write a checkpoint set (:mod:`common.checkpoint_set`: weights, optimiser, replay, counters and the
   batches seen per actor, of one moment, switched atomically) every ``checkpoint_every_updates`` and at exit.

The adversary's rewards are relabelled at sampling with the latest ``V_P`` received
(:func:`common.arl.relabel.relabel_adversary`); until one has arrived it owes but does not update.
It exits when the phase clock says ``done``, nothing is owed, and no transition came for a while.
"""

from __future__ import annotations

import json
import os
import queue
import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common.arl.relabel import relabel_adversary
from common.checkpoint_set import latest_set, write_set
from common.keys import RunKeys
from common.messages import (
    DropCounter,
    PhaseAnnouncement,
    Status,
    TransitionBatch,
    Weights,
    decode_or_drop,
    encode,
)
from common.sac.agent import SACAgent, set_torch_threads
from common.sac.networks import value_net_from_arrays
from common.sac.replay import ReplayBuffer
from common.service_config import run_shape
from common.zenoh_session import open_session
from services.guard import PhaseGate, SeqSeen, network_shapes, weights_fit
from services.runtime import Every, Rate, ServiceArgs, env_dims, log, stop_event, write_json_atomic

UPDATES_PER_TURN = 8
"""Gradient steps between two looks at the queue: ingesting stays prompt while a backlog is paid."""
REPUBLISH_S = 1.0
"""A learner that has not published for this long sends its current weights again (same version)."""
MAX_ACTORS_SHOWN = 1024
"""Most actors (the latest to send) whose ingested count the status carries (``ingested_by_actor``)."""
DRAIN_S = 1.0
"""After ``done``: how long without a transition before the learner's work is over."""


def run(args: ServiceArgs, role: str) -> int:
    cfg, svc = args.config, args.config.service
    service = f"learner_{role}"
    pid = args.process_id
    say = log(service, pid)
    stop = stop_event()
    keys = RunKeys(svc.run_id)
    obs_dim, act_dim, _ = env_dims(cfg)
    shape = run_shape(cfg, obs_dim, act_dim)
    sac = cfg.protagonist if role == "protagonist" else cfg.adversary
    seed = cfg.seed + (0 if role == "protagonist" else 1)
    set_torch_threads(1)
    agent = SACAgent(obs_dim, act_dim, sac, seed=seed)
    buffer = ReplayBuffer(obs_dim, act_dim, sac.buffer_size, seed=seed)
    ckpt_dir = args.run_dir / "checkpoints" / role
    counters: dict[str, Any] = {"ingested": 0, "ingested_own_phase": 0, "learned_transitions": 0, "updates": 0,
                                "version": 0, "value_version": 0, "batches": 0, "seq_gaps": 0}
    owed = 0.0
    replays = SeqSeen()
    by_actor: dict[str, int] = {}  # transitions ingested from each actor: the coordinator's sign of its progress
    durable: dict[str, int] = {}  # per actor: what the newest checkpoint set holds (SeqSeen.watermarks)
    incarnation = secrets.token_hex(8)  # new at every start: actors see a restart by it
    if (found := latest_set(ckpt_dir)) is not None:  # resume from the newest intact set, all of it
        saved = json.loads(found.file("learner.json").read_text())
        agent.load_checkpoint(found.file("agent.npz"))
        if found.has("replay.npz"):
            buffer = ReplayBuffer.load(found.file("replay.npz"))
        counters.update(saved["counters"])
        owed = float(saved["owed"])
        replays = SeqSeen.from_json(saved.get("seen", {}))
        by_actor.update(saved.get("by_actor", {}))
        durable.update(replays.watermarks())
        say(f"resumed from {found.path}: {counters['updates']} updates, version {counters['version']}")

    drops = DropCounter()
    gate = PhaseGate(drops)
    nets = network_shapes(cfg, obs_dim, act_dim)
    admitted: set[str] = set()  # actors named in the coordinator's credits (ever): the only ones ingested
    inbox: queue.Queue[tuple[TransitionBatch, bytes]] = queue.Queue()  # each batch with its bytes
    latest: dict[str, Any] = {"phase": None, "value": None, "value_version": -1}
    staleness: list[int] = []
    publish_lock = threading.Lock()
    # Read by status(), which answers queries from the moment its queryable is declared (before the loop).
    rates = {"updates": 0.0, "ingest": 0.0}
    agent_losses: dict[str, float] = {}

    if (insecure := svc.security_line()) is not None:
        say(insecure)
    with open_session(svc.zenoh_client(args.connect, service)) as session:
        def on_transitions(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            msg = decode_or_drop(data, shape, TransitionBatch, drops)
            if msg is None:
                return
            if msg.role != role or keys.actor_of(sample.key_expr) != msg.actor_id:
                drops.add("wrong_sender")
                return
            inbox.put((msg, data))

        def on_phase(sample: zenoh.Sample, trusted: bool = False) -> None:
            msg = decode_or_drop(sample.payload.to_bytes(), shape, PhaseAnnouncement, drops)
            if msg is not None and gate.offer(msg, trusted) is not None:
                note_phase(msg)

        def note_phase(msg: PhaseAnnouncement) -> None:
            latest["phase"] = msg
            admitted.update(msg.credits or ())  # whom the coordinator has given credit: the actors it admitted

        def confirm_phase() -> None:
            """Ask the coordinator about announcements held by the gate (``done``, a jump in seq)."""
            replies = []
            for reply in session.get(keys.phase, timeout=1.0):
                if reply.ok is not None:
                    msg = decode_or_drop(reply.ok.payload.to_bytes(), shape, PhaseAnnouncement, drops)
                    if msg is not None:
                        replies.append(msg)
            applied = gate.resolve(replies)
            if applied is not None:
                note_phase(applied)

        def on_value(sample: zenoh.Sample) -> None:
            msg = decode_or_drop(sample.payload.to_bytes(), shape, Weights, drops)
            if msg is None:
                return
            if msg.net != "value" or msg.role != "protagonist":
                drops.add("wrong_key")
            elif not weights_fit(msg, nets):
                drops.add("wrong_shape")
            elif msg.version > latest["value_version"]:
                latest["value"], latest["value_version"] = msg, msg.version

        def status() -> Status:
            return Status(run_id=svc.run_id, service=service, process_id=pid, time=time.time(),
                          counters={**counters, "backlog": owed_transitions(), "queue": inbox.qsize(),
                                    "buffer": len(buffer), "updates_per_s": rates["updates"],
                                    "ingest_per_s": rates["ingest"],
                                    "staleness_mean": float(np.mean(staleness)) if staleness else 0.0,
                                    "staleness_max": int(max(staleness)) if staleness else 0},
                          dropped=drops.snapshot(),
                          info={"pid": os.getpid(), "role": role, "losses": dict(agent_losses),
                                "ingested_by_actor": dict(list(by_actor.items())[-MAX_ACTORS_SHOWN:]),
                                "incarnation": incarnation,
                                # per actor, the last batch seq its newest checkpoint set holds (with every
                                # one before it): actors keep what is above it, and send it again when the
                                # incarnation changes (services/actor/retain.py)
                                **({"durable": dict(durable)} if svc.checkpoint_replay else {}),
                                # per actor, its newest seq and the holes below it: actors send again a
                                # batch lost in transit (services/actor/retain.py)
                                "received": replays.received()})

        def on_status_query(query: zenoh.Query) -> None:
            query.reply(keys.status(service, pid), encode(status(), shape.limits))

        session.declare_subscriber(keys.transitions_sub(role), on_transitions)
        session.declare_subscriber(keys.phase, on_phase)
        if role == "adversary":
            session.declare_subscriber(keys.value("protagonist"), on_value)
        session.declare_queryable(keys.status(service, pid), on_status_query)
        weights_pub = session.declare_publisher(keys.weights(role), congestion_control=zenoh.CongestionControl.BLOCK)
        value_pub = session.declare_publisher(keys.value(role), congestion_control=zenoh.CongestionControl.BLOCK)
        status_pub = session.declare_publisher(keys.status(service, pid))
        token = session.liveliness().declare_token(keys.alive(service, pid))  # after the subscribers

        def owed_transitions() -> float:
            """Transitions whose updates are still owed (what flow control bounds)."""
            return owed / sac.updates_per_step

        def publish() -> None:
            with publish_lock:
                weights_pub.put(encode(Weights(run_id=svc.run_id, role=role, net="policy",  # type: ignore[arg-type]
                                               version=counters["version"], tensors=agent.export_policy(),
                                               meta={"activation": "relu", "squash": "tanh"}), shape.limits))
                if role == "protagonist":
                    counters["value_version"] = counters["version"]
                    value_pub.put(encode(Weights(run_id=svc.run_id, role=role, net="value",  # type: ignore[arg-type]
                                                 version=counters["value_version"], tensors=agent.export_value(),
                                                 meta={"activation": "relu"}), shape.limits))

        def checkpoint() -> None:
            # One set: weights + optimiser, replay, counters, and what was ingested from whom, of one moment.
            learner = {"counters": counters, "owed": owed, "time": time.time(), "seen": replays.to_json(),
                       "by_actor": by_actor}
            writers: dict[str, Callable[[Path], None]] = {
                "agent.npz": agent.save_checkpoint,
                "learner.json": lambda path: write_json_atomic(path, learner)}
            if svc.checkpoint_replay:
                writers["replay.npz"] = buffer.save
            watermarks = replays.watermarks()
            write_set(ckpt_dir, writers, meta={"role": role, "updates": counters["updates"],
                                               "version": counters["version"], "ingested": counters["ingested"]})
            durable.clear()
            durable.update(watermarks)

        # Late join: the current phase and V_P (the coordinator answers), then version 0 (or the resumed one).
        # A restarted learner goes on above every version it published before (the coordinator holds the
        # newest): receivers ignore a version they have seen, so an older number would never be adopted.
        for reply in session.get(keys.weights(role), timeout=1.0):
            if reply.ok is not None:
                held = decode_or_drop(reply.ok.payload.to_bytes(), shape, Weights, drops)
                if held is not None and held.role == role and held.version >= counters["version"]:
                    say(f"the run already has version {held.version} of {role}: going on from {held.version + 1}")
                    counters["version"] = held.version + 1
        for key in [keys.phase] + ([keys.value("protagonist")] if role == "adversary" else []):
            for reply in session.get(key, timeout=1.0):
                if reply.ok is not None:
                    if key == keys.phase:
                        on_phase(reply.ok, trusted=True)  # the coordinator's queryable
                    else:
                        on_value(reply.ok)
        publish()
        say(f"ready: obs_dim {obs_dim}, act_dim {act_dim}, updates_per_step {sac.updates_per_step}")

        update_rate, ingest_rate = Rate(), Rate()
        every_status = Every(svc.status_every_s)
        every_republish = Every(REPUBLISH_S)
        since_publish = 0
        since_checkpoint = 0
        last_ingest = time.monotonic()
        value_net = None
        value_net_version = -1
        while not stop.is_set():
            if gate.pending():
                confirm_phase()
            # 1-2. ingest what came, and count what it owes
            got = 0
            while True:
                try:
                    batch, data = inbox.get(timeout=0.02 if owed < 1.0 and got == 0 else 0.0)
                except queue.Empty:
                    break
                got += 1
                phase_now = latest["phase"]
                if phase_now is not None and phase_now.credits is not None and batch.actor_id not in admitted:
                    drops.add("not_admitted")  # no credit was ever given to it: not an actor of this run
                    continue
                if not replays.first_time(batch.actor_id, batch.seq, data):
                    drops.add("duplicate")  # this very batch was ingested already (a replay)
                    continue
                counters["ingested"] += batch.n  # stale ones too: flow control counts them as done
                by_actor[batch.actor_id] = by_actor.pop(batch.actor_id, 0) + batch.n  # (the newest last)
                last_ingest = time.monotonic()
                if svc.max_staleness_versions and (
                        counters["version"] - int(batch.policy_versions.min()) > svc.max_staleness_versions):
                    drops.add("stale")
                    continue
                counters["seq_gaps"] = replays.holes()  # a batch lost in transit (a resent one fills it)
                buffer.add_batch(batch.obs, batch.actions, batch.rewards, batch.next_obs,
                                 batch.terminated, batch.truncated)
                counters["batches"] += 1
                staleness.extend((counters["version"] - batch.policy_versions).tolist())
                del staleness[:-1000]
                if batch.phase == role:
                    counters["ingested_own_phase"] += batch.n
                    learnable = min(batch.n, max(0, len(buffer) - sac.learning_starts))
                    counters["learned_transitions"] += learnable
                    owed += learnable * sac.updates_per_step
                if got >= 64:
                    break

            # 3. pay what is owed, a few updates per turn
            if role == "adversary" and latest["value"] is not None and latest["value_version"] != value_net_version:
                try:
                    # the decoded arrays are read-only views of the message: torch wants its own copy
                    value_net = value_net_from_arrays({k: np.array(v) for k, v in latest["value"].tensors.items()})
                    value_net_version = latest["value_version"]
                    counters["value_version"] = value_net_version
                except ValueError:
                    drops.add("bad_value_net")
                    value_net_version = latest["value_version"]
            can_update = role == "protagonist" or value_net is not None
            n_updates = min(int(owed), UPDATES_PER_TURN) if can_update else 0
            if n_updates:  # one call: the batches of all these updates sampled (and relabelled) at once
                sampled = buffer.sample(n_updates * sac.batch_size)
                if value_net is not None:
                    sampled = relabel_adversary(sampled, value_net)
                agent_losses = agent.update(sampled, n_updates=n_updates)
                owed -= n_updates
            counters["updates"] += n_updates
            since_publish += n_updates
            since_checkpoint += n_updates
            phase = latest["phase"]
            my_phase_over = phase is not None and phase.phase != role
            if since_publish >= svc.weights_every_updates or (since_publish and owed < 1.0 and my_phase_over):
                counters["version"] += 1
                publish()
                since_publish = 0
                every_republish.next = time.monotonic() + REPUBLISH_S
            elif every_republish():
                publish()  # the same version again: whoever joined (or restarted) since gets it
            if since_checkpoint >= svc.checkpoint_every_updates:
                checkpoint()
                since_checkpoint = 0
            if every_status():
                rates["updates"] = update_rate(counters["updates"])
                rates["ingest"] = ingest_rate(counters["ingested"])
                status_pub.put(encode(status(), shape.limits))
            if (phase is not None and phase.phase == "done" and owed < 1.0 and inbox.empty()
                    and time.monotonic() - last_ingest > DRAIN_S):
                break

        checkpoint()
        status_pub.put(encode(status(), shape.limits))
        say(f"stopping: {counters['ingested']} transitions ingested, {counters['updates']} updates, "
            f"version {counters['version']}, dropped {drops.snapshot()}")
        time.sleep(svc.linger_s)  # a closing session drops what is still queued: let it go out first
        token.undeclare()
    return 0


def main(role: str) -> int:
    from services.runtime import exit_on_setup_error, parser, service_args

    service = f"learner_{role}"
    args = parser(service, f"The {role} learner: replay buffer, SAC updates, versioned weights.").parse_args()
    return exit_on_setup_error(service, lambda: run(service_args(service, args), role))


__all__ = ["main", "run"]


