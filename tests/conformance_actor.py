"""A minimal arl actor written from docs/protocol.md alone: it imports nothing of this project.

``python tests/conformance_actor.py --connect tcp/127.0.0.1:PORT --run-id ID --credentials DIR
--actor-id ID --adversary-horizon H_A --repeat K`` joins a running run as one more actor, runs the
episodes its tickets allow and the evaluation starts it is given, and prints one JSON line when the
run is done (``{"episodes": [...], "eval_episodes": n, ...}``).

Its environment is its own: a stand-in for the robot a team would attach, here a point mass in a grid
maze like ``configs/smoke.yaml``'s (cells ``[col, col + 1) x [row, row + 1)``, the observation ``(x, y)``,
an action a velocity of at most one cell a step, the goal's cell pays ``+1`` and ends the episode, any
other step costs ``0.04 + 0.01 |a|``). Only what the protocol fixes has to match: ``obs_dim``,
``act_dim`` and the number of evaluation starts. The protocol's section numbers are cited as ``§``.
"""

from __future__ import annotations

import argparse
import json
import math
import secrets
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

SCHEMA = 5  # §4
MAX_SEQ_JUMP = 10_000  # §8
EVAL_ID_BASE = 2**62  # §5.2: ticket ids are below 2^62


# --- the environment (the actor's own) -------------------------------------------------------------------
class GridMaze:
    def __init__(self, layout: list[str], horizon: int, rng: np.random.Generator) -> None:
        self.layout, self.horizon, self.rng = layout, horizon, rng
        self.x = self.y = 0.0
        self.t = 0
        cells = [(r, c) for r, row in enumerate(layout) for c, ch in enumerate(row)]
        self.reset_cell = next(cell for cell in cells if layout[cell[0]][cell[1]] == "S")
        # the evaluation starts: the centre of every free non-goal cell, row by row (the env's list)
        self.eval_starts = [(c + 0.5, r + 0.5) for r, c in cells if layout[r][c] in ".S"]

    def _free(self, x: float, y: float) -> bool:
        r, c = math.floor(y), math.floor(x)
        return 0 <= r < len(self.layout) and 0 <= c < len(self.layout[r]) and self.layout[r][c] != "#"

    def reset(self, start: Any) -> np.ndarray:
        if start == "train":
            r, c = self.reset_cell
            self.x, self.y = c + self.rng.uniform(0.1, 0.9), r + self.rng.uniform(0.1, 0.9)
        elif start != "current":  # an explicit position
            self.x, self.y = start
        self.t = 0
        return np.array([self.x, self.y], np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, bool]:
        a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        norm = float(np.linalg.norm(a))
        if norm > 1.0:
            a = a / norm
        for dx, dy in ((a[0], a[1]), (a[0], 0.0), (0.0, a[1]), (0.0, 0.0)):
            if self._free(self.x + dx, self.y + dy):
                self.x, self.y = self.x + dx, self.y + dy
                break
        self.t += 1
        success = self.layout[int(self.y)][int(self.x)] == "G"
        reward = 1.0 if success else -0.04 - 0.01 * min(norm, 1.0)
        truncated = not success and self.t >= self.horizon
        return np.array([self.x, self.y], np.float32), reward, success, truncated, success


# --- the wire (§3) --------------------------------------------------------------------------------------
def arr(a: np.ndarray, dtype: str) -> dict[str, Any]:
    wire = {"float32": "<f4", "int64": "<i8", "bool": "u1"}[dtype]
    a = np.ascontiguousarray(np.asarray(a).astype(wire))
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def unarr(m: dict[str, Any]) -> np.ndarray:
    dtype = {"float32": "<f4", "int64": "<i8", "bool": "u1", "uint8": "u1"}[m["dtype"]]
    return np.frombuffer(m["data"], dtype=dtype).reshape(m["shape"])


def pack(kind: str, run_id: str, **fields: Any) -> bytes:
    return msgpack.packb({"schema": SCHEMA, "kind": kind, "run_id": run_id, **fields}, use_bin_type=True)


def unpack(data: bytes, kind: str, run_id: str) -> dict[str, Any] | None:
    try:
        m = msgpack.unpackb(data, raw=False)
    except Exception:
        return None
    if not isinstance(m, dict) or m.get("schema") != SCHEMA or m.get("kind") != kind or m.get("run_id") != run_id:
        return None
    return m


# --- the policy (§10.2) ------------------------------------------------------------------------------------
class Policy:
    def __init__(self, tensors: dict[str, Any], act_dim: int) -> None:
        self.layers = []
        i = 0
        while f"weights.{i}" in tensors:
            self.layers.append((unarr(tensors[f"weights.{i}"]).astype(np.float32),
                                unarr(tensors[f"biases.{i}"]).astype(np.float32)))
            i += 1
        self.act_dim = act_dim

    def act(self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False) -> np.ndarray:
        x = np.asarray(obs, np.float32)[None]
        with np.errstate(all="ignore"):
            for j, (w, b) in enumerate(self.layers):
                x = x @ w + b
                if j < len(self.layers) - 1:
                    x = np.maximum(x, 0.0)
            mean, log_std = x[0, :self.act_dim], np.clip(x[0, self.act_dim:], -20.0, 2.0)
            u = mean if deterministic else mean + np.exp(log_std) * rng.standard_normal(self.act_dim)
            a = np.tanh(u).astype(np.float32)
        return np.nan_to_num(a, nan=0.0)


class AbandonError(Exception):
    pass


# --- the actor (§10.4) --------------------------------------------------------------------------------------
class Actor:
    def __init__(self, args: argparse.Namespace) -> None:
        self.a = args
        self.run, self.me = args.run_id, args.actor_id
        self.prefix = f"arl/{self.run}"
        self.rng = np.random.default_rng(args.seed)
        self.env = GridMaze(json.loads(args.layout), args.horizon, self.rng)
        self.lock = threading.Condition()
        self.phase: dict[str, Any] | None = None
        self.suspect = False
        self.weights: dict[str, tuple[int, Policy]] = {}
        self.steps = 0  # training transitions: what credits count (§8)
        self.started: dict[tuple[int, str], int] = {}
        self.pool: dict[tuple[int, str], list[int]] = {}
        self.used: set[int] = set()
        self.eval_done: set[tuple[int, int]] = set()
        self.eval_count = 0
        self.seq = {"adversary": 0, "protagonist": 0}
        self.rows: dict[str, list[tuple[Any, ...]]] = {"adversary": [], "protagonist": []}
        self.tags: dict[str, tuple[int, str] | None] = {"adversary": None, "protagonist": None}
        self.reported: list[int] = []
        self.secret = secrets.token_urlsafe(32)

    # --- session ---------------------------------------------------------------------------------------
    def open(self) -> zenoh.Session:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([self.a.connect]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        password = (Path(self.a.credentials) / "actor.password").read_text().strip()  # §1
        conf.insert_json5("transport/auth/usrpwd/user", '"actor"')
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
        return zenoh.open(conf)

    def on_phase(self, sample: zenoh.Sample, trusted: bool = False) -> None:
        m = unpack(sample.payload.to_bytes(), "phase", self.run)
        if m is None:
            return
        with self.lock:
            cur = self.phase
            if cur is not None and m["seq"] <= cur["seq"]:
                return  # old: ignored (§7, not a drop)
            if not trusted and (cur is None or m["phase"] == "done" or m["seq"] - cur["seq"] > MAX_SEQ_JUMP):
                self.suspect = True  # ask the coordinator's queryable (§8)
                return
            self.phase = m
            self.lock.notify_all()

    def on_weights(self, sample: zenoh.Sample) -> None:
        m = unpack(sample.payload.to_bytes(), "weights", self.run)
        if m is None or m.get("net") != "policy" or str(sample.key_expr) != f"{self.prefix}/weights/{m.get('role')}":
            return
        with self.lock:
            held = self.weights.get(m["role"])
            if held is None or m["version"] > held[0]:
                self.weights[m["role"]] = (m["version"], Policy(m["tensors"], self.a.act_dim))
                self.lock.notify_all()

    def on_status(self, query: zenoh.Query) -> None:
        key = f"{self.prefix}/status/actor/{self.me}"
        query.reply(key, pack("status", self.run, service="actor", process_id=self.me, time=time.time(),
                              counters={"steps": self.steps, "episodes": len(self.reported)}, dropped={},
                              info={"writer": "tests/conformance_actor.py"}))

    def confirm(self) -> None:
        for reply in self.session.get(f"{self.prefix}/phase", timeout=1.0):
            if reply.ok is not None:
                self.suspect = False
                self.on_phase(reply.ok, trusted=True)

    def fetch_tickets(self) -> bool:
        ask = pack("tickets", self.run, actor_id=self.me, secret=self.secret, iteration=0, phase="adversary",
                   ids=arr(np.zeros(0), "int64"))
        answered = False
        for reply in self.session.get(f"{self.prefix}/tickets/{self.me}", payload=ask, timeout=2.0):
            m = None if reply.ok is None else unpack(reply.ok.payload.to_bytes(), "tickets", self.run)
            if m is None or m["actor_id"] != self.me:
                continue
            answered = True
            with self.lock:
                tag = (m["iteration"], m["phase"])
                pool = self.pool.setdefault(tag, [])
                pool.extend(int(i) for i in unarr(m["ids"]) if int(i) not in self.used and int(i) not in pool)
        return answered

    # --- sending -------------------------------------------------------------------------------------------
    def send(self, role: str) -> None:
        rows, tag = self.rows[role], self.tags[role]
        if not rows or tag is None:
            return
        cols = list(zip(*rows, strict=True))
        self.pubs[role].put(pack(
            "transitions", self.run, role=role, actor_id=self.me, seq=self.seq[role], iteration=tag[0],
            phase=tag[1], episode_ids=arr(np.array(cols[0]), "int64"), policy_versions=arr(np.array(cols[1]), "int64"),
            obs=arr(np.array(cols[2]), "float32"), actions=arr(np.array(cols[3]), "float32"),
            rewards=arr(np.array(cols[4]), "float32"), next_obs=arr(np.array(cols[5]), "float32"),
            terminated=arr(np.array(cols[6]), "bool"), truncated=arr(np.array(cols[7]), "bool"),
            actor_kind="sim", robot_id=""))  # §5.1: provenance
        self.seq[role] += 1
        rows.clear()

    def flush(self) -> None:
        for role in self.rows:
            self.send(role)

    def store(self, role: str, tag: tuple[int, str], row: tuple[Any, ...]) -> None:
        if self.tags[role] != tag:
            self.send(role)  # a batch holds one (iteration, phase) tag (§5.1)
            self.tags[role] = tag
        self.rows[role].append(row)

    # --- one transition's gate (§10.3) ----------------------------------------------------------------------
    def before_step(self, role: str) -> tuple[tuple[int, str], int, Policy]:
        flushed = False
        with self.lock:
            while True:
                if self.suspect:  # a "done" or a seq jump: believed only once the coordinator confirms (§8)
                    self.lock.release()
                    try:
                        self.confirm()
                    finally:
                        self.lock.acquire()
                p = self.phase
                if p is None or p["phase"] in ("evaluation", "done"):
                    raise AbandonError
                credit = p["credits"].get(self.me, 0) if p["credits"] is not None else math.inf
                if self.steps < credit:
                    break
                if not flushed:  # §8: send what the credit paid for before waiting for more
                    self.lock.release()
                    try:
                        self.flush()
                    finally:
                        self.lock.acquire()
                    flushed = True
                self.lock.wait(0.1)
            self.steps += 1
            version, policy = self.weights[role]
            return (p["iteration"], p["phase"]), version, policy

    def episode(self, ticket_tag: tuple[int, str], episode_id: int) -> None:
        env, k, h_a = self.env, self.a.repeat, self.a.adversary_horizon
        obs = env.reset("train")
        adv_return = prot_return = 0.0
        adv_steps = prot_steps = 0
        versions = {"adversary": 0, "protagonist": 0}
        terminated = success = False
        while adv_steps < h_a:
            decisions_left = -(-(h_a - adv_steps) // k)
            tag, version, policy = self.before_step("adversary")
            versions["adversary"] = version
            action = policy.act(obs, self.rng)
            for _ in range(k):
                next_obs, reward, terminated, _truncated, success = env.step(action)
                adv_steps += 1
                adv_return += reward
                if terminated or adv_steps == h_a:
                    break
            last = adv_steps == h_a
            stored = (-reward * decisions_left if success else reward) if terminated else 0.0
            self.store("adversary", tag, (episode_id, version, obs, action, stored, next_obs, terminated,
                                          last and not terminated))
            obs = next_obs
            if terminated:
                break
        handover = obs
        if terminated:
            success = False  # the task ended on the adversary's step: no protagonist success
        else:
            obs = env.reset("current") if h_a > 0 else obs
            handover = obs
            for step in range(1, self.a.horizon + 1):
                tag, version, policy = self.before_step("protagonist")
                versions["protagonist"] = version
                action = policy.act(obs, self.rng)
                next_obs, reward, terminated, truncated, solved = env.step(action)
                prot_steps += 1
                prot_return += reward
                success = success or solved
                truncated = truncated or step == self.a.horizon  # §10.3: true on step H_P, even if terminated
                self.store("protagonist", tag, (episode_id, version, obs, action, reward, next_obs, terminated,
                                                truncated))
                obs = next_obs
                if terminated or truncated:
                    break
        self.flush()
        self.reports.put(pack(
            "episode", self.run, actor_id=self.me, episode_id=episode_id, iteration=ticket_tag[0],
            phase=ticket_tag[1], is_eval=False, start="train", start_index=-1, protagonist_return=prot_return,
            adversary_return=adv_return, success=success, terminated=bool(terminated), adversary_steps=adv_steps,
            protagonist_steps=prot_steps, adversary_version=versions["adversary"],
            protagonist_version=versions["protagonist"], actor_steps=self.steps,
            handover=[float(v) for v in handover], actor_kind="sim", robot_id="", stop_reason=""))
        self.reported.append(episode_id)

    def evaluate(self, p: dict[str, Any], index: int) -> None:
        deadline = time.monotonic() + 30.0
        with self.lock:
            while self.weights["protagonist"][0] < p["eval_version"] and time.monotonic() < deadline:
                self.lock.wait(0.1)
            version, policy = self.weights["protagonist"]
        env = self.env
        obs = env.reset(env.eval_starts[index])
        start_obs, ret, steps, success, terminated = obs, 0.0, 0, False, False
        for _ in range(self.a.horizon):
            obs, reward, terminated, truncated, solved = env.step(policy.act(obs, self.rng, deterministic=True))
            ret, steps, success = ret + reward, steps + 1, success or solved
            if terminated or truncated:
                break
        self.reports.put(pack(
            "episode", self.run, actor_id=self.me, episode_id=EVAL_ID_BASE + self.eval_count,
            iteration=p["iteration"], phase="evaluation", is_eval=True, start="eval", start_index=index,
            protagonist_return=ret, adversary_return=0.0, success=success, terminated=bool(terminated),
            adversary_steps=0, protagonist_steps=steps, adversary_version=0, protagonist_version=version,
            actor_steps=self.steps, handover=[float(v) for v in start_obs], actor_kind="sim", robot_id="",
            stop_reason=""))
        self.eval_count += 1

    def main(self) -> dict[str, Any]:
        self.session = session = self.open()
        try:
            session.declare_queryable(f"{self.prefix}/status/actor/{self.me}", self.on_status)
            session.declare_subscriber(f"{self.prefix}/phase", self.on_phase)
            session.declare_subscriber(f"{self.prefix}/weights/*", self.on_weights)
            block = zenoh.CongestionControl.BLOCK
            self.pubs = {role: session.declare_publisher(f"{self.prefix}/transitions/{role}/{self.me}",
                                                         congestion_control=block) for role in self.rows}
            self.reports = session.declare_publisher(f"{self.prefix}/episodes/{self.me}", congestion_control=block)
            while not self.fetch_tickets():  # binds the id to the secret, before the token (§10.4)
                time.sleep(0.2)
            while self.phase is None or len(self.weights) < 2:
                for key in ("phase", "weights/adversary", "weights/protagonist"):
                    for reply in session.get(f"{self.prefix}/{key}", timeout=1.0):
                        if reply.ok is not None:
                            (self.on_phase(reply.ok, trusted=True) if key == "phase" else self.on_weights(reply.ok))
                time.sleep(0.1)
            token = session.liveliness().declare_token(f"{self.prefix}/alive/actor/{self.me}")
            self.loop()
            self.flush()
            time.sleep(1.0)  # §1: let what is queued leave before closing
            token.undeclare()
        finally:
            session.close()
        project = sorted(m for m in sys.modules if m.split(".")[0] in ("common", "services", "bench"))
        return {"actor_id": self.me, "episodes": self.reported, "eval_episodes": self.eval_count,
                "steps": self.steps, "batches": dict(self.seq), "project_modules": project}

    def loop(self) -> None:
        while True:
            if self.suspect:
                self.confirm()
            with self.lock:
                p = self.phase
                assert p is not None
            if p["phase"] == "done":
                return
            if p["phase"] == "evaluation":
                owed = (p["eval_starts"] or {}).get(self.me)
                todo = [] if owed is None else [i for i in unarr(owed).tolist()
                                                if (p["eval_round"], i) not in self.eval_done]
                if todo:
                    self.eval_done.add((p["eval_round"], todo[0]))
                    self.evaluate(p, todo[0])
                else:
                    self.wait_change(p)
                continue
            tag = (p["iteration"], p["phase"])
            if p["tickets"] is not None and self.started.get(tag, 0) >= p["tickets"].get(self.me, 0):
                self.wait_change(p)
                continue
            with self.lock:
                pool = self.pool.get(tag, [])
                ticket = pool.pop() if pool else None
            if p["tickets"] is None:  # free-running: no tickets, the actor's own episode ids (§8)
                ticket = len(self.reported) + len(self.used)
            if ticket is None:
                if not self.fetch_tickets() or not self.pool.get(tag):
                    time.sleep(0.05)
                continue
            self.used.add(ticket)
            self.started = {tag: self.started.get(tag, 0) + 1}
            try:
                self.episode(tag, ticket)
            except AbandonError:
                self.flush()  # the episode is abandoned, not reported (§10.3)

    def wait_change(self, p: dict[str, Any]) -> None:
        with self.lock:
            if self.phase is p and not self.suspect:
                self.lock.wait(0.1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--connect", required=True)
    ap.add_argument("--run-id", required=True)
    ap.add_argument("--credentials", required=True, help="the run's credentials folder (actor.password)")
    ap.add_argument("--actor-id", required=True)
    ap.add_argument("--adversary-horizon", type=int, required=True, help="H_A: arl.adversary_horizon")
    ap.add_argument("--repeat", type=int, default=1, help="arl.adversary_action_repeat")
    ap.add_argument("--horizon", type=int, required=True, help="H_P: the env's horizon")
    ap.add_argument("--layout", required=True, help="the maze as a JSON list of rows")
    ap.add_argument("--act-dim", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    result = Actor(ap.parse_args()).main()
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
