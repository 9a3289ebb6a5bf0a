"""The distributed service end to end: real processes, real Zenoh on 127.0.0.1 (multicast off).

Each test runs ``arl run`` (or single services) as subprocesses with bounded waits, and checks what the
run left in its directory and that every process it started has exited.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
import zenoh

from common.checkpoint_set import CheckpointSet, latest_set
from common.keys import RunKeys
from common.messages import Status
from common.roles import learners_for
from common.service_config import load_service_config
from common.zenoh_session import loopback_client_config, open_session
from services.launch import query_status

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
RUN_TIMEOUT_S = 150


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


def arl_run(out: Path, *overrides: str, timeout: float = RUN_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    args = [sys.executable, "-m", "common.cli", "run", str(SMOKE), "--out", str(out)]
    for item in overrides:
        args += ["--set", item]
    return subprocess.run(args, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=timeout)


def processes_of(port: int) -> list[str]:
    """Command lines of live processes that name the run's router endpoint (services and router)."""
    needle = f"tcp/127.0.0.1:{port}"
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmd = (Path("/proc") / pid / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if needle in cmd and int(pid) != os.getpid():  # (run dirs are under pytest's tmp: match no names)
            found.append(f"{pid}: {cmd}")
    return found


def metrics(out: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def learner_counters(out: Path, role: str) -> dict[str, Any]:
    return json.loads(current_checkpoint(out, role).file("learner.json").read_text())["counters"]


def current_checkpoint(out: Path, role: str) -> CheckpointSet:
    """The role's newest intact checkpoint set (there must be one)."""
    found = latest_set(out / "checkpoints" / role)
    assert found is not None, f"no checkpoint set for {role} under {out}"
    return found


def transitions_sent(out: Path) -> int:
    """What the actors say they sent, from their last log line."""
    total = 0
    for log in (out / "logs").glob("*actor-*.log"):  # (hardware actors' too)
        found = re.findall(r"(\d+) transitions sent", log.read_text())
        assert found, log
        total += int(found[-1])
    return total


def check_replay_exactly_once(out: Path, actors_logged: bool = True) -> dict[str, int]:
    """Every transition any actor sent is in its learner's replay (the newest checkpoint set), none twice,
    no seq gap left. Returns the replay's size per role. ``actors_logged=False`` where the actors' logs are
    not in ``out`` (compose) or not whole (a SIGKILLed actor logs no final count): the replays are then
    checked against the learners' own counts and seqs only."""
    from common.sac.arrays import load_npz

    sizes = {}
    for role in ("protagonist", "adversary"):
        counters = learner_counters(out, role)
        replay = load_npz(current_checkpoint(out, role).file("replay.npz"))
        rows = np.concatenate([replay["obs"], replay["actions"], replay["next_obs"]], axis=1)
        assert len(np.unique(rows, axis=0)) == len(rows), f"{role}: a transition is in the replay twice"
        assert len(rows) == counters["ingested"], role
        assert counters["seq_gaps"] == 0, role
        sizes[role] = len(rows)
    if actors_logged:
        assert sum(sizes.values()) == transitions_sent(out)
    return sizes


def resent(out: Path, why: str) -> int:
    """Batches the actors sent again, from their logs: ``why`` is ``restart`` or ``lost``."""
    pattern = r"sent (\d+) batches again: a learner restarted" if why == "restart" else r"resent (\d+) batches lost"
    return sum(int(n) for log in (out / "logs").glob("*actor-*.log") for n in re.findall(pattern, log.read_text()))


def check_complete_run(out: Path, proc: subprocess.CompletedProcess[str], tickets: bool = True,
                       lossless: bool = True) -> dict[str, Any]:
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    arl = cfg["arl"]
    expected = {}
    for i in range(arl["iterations"]):
        if arl["adversary_episodes"]:
            expected[f"{i}/adversary"] = arl["adversary_episodes"]
        expected[f"{i}/protagonist"] = arl["protagonist_episodes"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["done"] and summary["counts"] == expected
    counted: dict[str, int] = {}
    for m in metrics(out):
        if m["kind"] == "episode" and m["counted"]:
            key = f"{m['iteration']}/{m['phase']}"
            counted[key] = counted.get(key, 0) + 1
    assert counted == expected  # exact, per phase: no episode lost, none counted twice
    if tickets:  # no episode runs past its phase's quota, so every episode received was counted
        assert summary["episodes"]["uncounted"] == 0 and summary["episodes"]["received"] == sum(expected.values())
    for role in learners_for(load_service_config(out / "config.yaml", [])):  # the learners the run has
        for name in ("agent.npz", "replay.npz", "learner.json"):
            assert current_checkpoint(out, role).has(name)
        if lossless:
            assert learner_counters(out, role)["seq_gaps"] == 0
    for name in ("evaluations.json", "heatmap.png", "evaluation.md", "coordinator_state.json"):
        assert (out / name).is_file(), name
    evals = [m for m in metrics(out) if m["kind"] == "eval"]
    assert len(evals) == arl["iterations"] + 0  # every_iterations: 1 in smoke.yaml (the last one is the final)
    assert processes_of(cfg["service"]["router_port"]) == []
    return summary


@pytest.mark.slow
def test_smoke_run_with_two_actors_completes_with_exact_counts(tmp_path: Path) -> None:
    t0 = time.monotonic()
    proc = arl_run(tmp_path, "service.actors=2")
    check_complete_run(tmp_path, proc)
    ingested = sum(learner_counters(tmp_path, role)["ingested"] for role in ("protagonist", "adversary"))
    assert ingested == transitions_sent(tmp_path)  # every transition sent reached its learner
    joined = {m["process_id"] for m in metrics(tmp_path) if m["kind"] == "membership" and m["event"] == "join"}
    assert {"actor-0", "actor-1", "learner_protagonist", "learner_adversary"} <= joined
    for actor_id in ("actor-0", "actor-1"):  # each actor is its own principal (docs/reliability.md)
        assert f"authenticates as actor.{actor_id}" in (tmp_path / "logs" / f"{actor_id}.log").read_text()
    assert "done." in proc.stdout
    print(f"smoke run: {time.monotonic() - t0:.1f} s")
    check_tensorboard(tmp_path)
    check_final_evaluation(tmp_path)


@pytest.mark.slow
def test_a_held_and_exploring_adversary_runs_the_same_algorithm_in_the_service(tmp_path: Path) -> None:
    """``adversary_action_repeat``, ``adversary_epsilon`` and ``adversary_random_share`` (docs/algorithm.md)
    through ``arl run``: exact counts, every transition sent reaches its learner, and the adversary sends
    one transition a decision."""
    proc = arl_run(tmp_path, "service.actors=2", "arl.adversary_action_repeat=2", "arl.adversary_epsilon=0.3",
                   "arl.adversary_random_share=0.5")
    check_complete_run(tmp_path, proc)
    ingested = {role: learner_counters(tmp_path, role)["ingested"] for role in ("protagonist", "adversary")}
    assert sum(ingested.values()) == transitions_sent(tmp_path)
    episodes = [m for m in metrics(tmp_path) if m["kind"] == "episode" and m["counted"]]
    # H_A = 4 env steps held 2 at a time: 2 decisions an episode, fewer only where the goal ended it early
    decisions = sum(-(-m["adversary_steps"] // 2) for m in episodes)
    assert ingested["adversary"] == decisions
    assert max(m["adversary_steps"] for m in episodes) == 4 and decisions < sum(m["adversary_steps"] for m in episodes)
    # the instruments of arl train, recorded by the service too (docs/algorithm.md)
    assert all(len(m["handover"]) == 2 for m in episodes)
    evaluations = json.loads((tmp_path / "evaluations.json").read_text())
    inst = evaluations[-1]["instruments"]
    assert len(inst["value_protagonist"]) == evaluations[-1]["starts"]
    assert sum(inst["handover_counts"].values()) == 8  # the counted episodes of the last iteration
    assert inst["optimum_end_path_steps"] >= 0 and inst["value_version"] >= 1
    assert inst["protagonist/alpha"] > 0 and "protagonist/entropy" in inst  # from the learners' status
    # the adversary's alpha is there once its learner has updated (here it has at most 24 transitions in its own
    # phases, fewer than its learning_starts of 32, so it has not)
    assert ("adversary/alpha" in inst) == (learner_counters(tmp_path, "adversary")["updates"] > 0)


def check_final_evaluation(out: Path) -> None:
    """The actors' evaluation equals the reference evaluator's, on the protagonist's final checkpoint."""
    from common.arl.evaluate import evaluate
    from common.envs.factory import make_env
    from common.sac.agent import SACAgent
    from common.sac.numpy_policy import NumpyPolicy
    from common.service_config import load_service_config

    cfg = load_service_config(out / "config.yaml", [])
    final = json.loads((out / "evaluations.json").read_text())[-1]
    assert final["protagonist_version"] == learner_counters(out, "protagonist")["version"]
    assert len(final["actors"]) == 2 and sum(final["actors"].values()) == final["starts"]  # both actors took part
    env = make_env(cfg.env)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = SACAgent(obs_dim, act_dim, cfg.protagonist, seed=cfg.seed)
    agent.load_checkpoint(current_checkpoint(out, "protagonist").file("agent.npz"))
    policy = NumpyPolicy(agent.export_policy())
    reference = evaluate(env, lambda obs: policy.act(obs, deterministic=True))
    env.close()
    assert [p["return"] for p in final["per_start"]] == pytest.approx([p["return"] for p in reference["per_start"]],
                                                                     abs=1e-5)
    assert final["success_rate"] == reference["success_rate"]


def check_tensorboard(out: Path) -> None:
    """The event files hold the evaluations and the progress, readable by TensorBoard's own reader."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    board = EventAccumulator(str(out / "tensorboard"))
    board.Reload()
    tags = set(board.Tags()["scalars"])
    assert {"eval/success_rate", "eval/mean_return", "progress/transitions_per_s", "progress/updates_per_s"} <= tags
    evals = [m for m in metrics(out) if m["kind"] == "eval"]
    points = board.Scalars("eval/success_rate")
    assert [p.value for p in points] == pytest.approx([m["success_rate"] for m in evals])
    # per role, from the learners' status: SAC's metrics once it has updated, its counters always
    for role in ("protagonist", "adversary"):
        assert {f"{role}/{name}" for name in ("updates_per_s", "replay_size", "staleness_mean")} <= tags, role
        if learner_counters(out, role)["updates"] > 0:
            assert {f"{role}/{name}" for name in ("critic_loss", "actor_loss", "alpha_loss", "value_loss", "qf_mean",
                                                  "alpha", "entropy")} <= tags, role
            assert board.Scalars(f"{role}/alpha")[-1].value > 0
    assert board.Scalars("protagonist/replay_size")[-1].value > 0
    # per phase: the adversary's mean return and the protagonist's success, over each phase's counted episodes
    episodes = [m for m in metrics(out) if m["kind"] == "episode" and m["counted"]]
    for phase in ("adversary", "protagonist"):
        ended = sorted({m["iteration"] for m in episodes if m["phase"] == phase})
        want_success = [np.mean([m["success"] for m in episodes if (m["iteration"], m["phase"]) == (it, phase)])
                        for it in ended]
        assert [p.value for p in board.Scalars(f"phase/{phase}/protagonist_success")] == pytest.approx(want_success)
        want_return = [np.mean([m["adversary_return"] for m in episodes
                                if (m["iteration"], m["phase"]) == (it, phase) and m["adversary_steps"]])
                       for it in ended]
        assert [p.value for p in board.Scalars(f"phase/{phase}/adversary_return")] == pytest.approx(want_return)


@pytest.mark.slow
def test_a_free_running_run_completes_with_exact_counts(tmp_path: Path) -> None:
    """No credits and no tickets: actors run ahead, episodes past a quota are received but not counted."""
    # No updates (learning_starts past the run): free-running actors flood the learners, which would owe
    # one update for each of their transitions.
    proc = arl_run(tmp_path, "service.max_lag_steps=0", "protagonist.learning_starts=10000000",
                   "adversary.learning_starts=10000000")
    summary = check_complete_run(tmp_path, proc, tickets=False)
    assert summary["episodes"]["received"] == summary["episodes"]["counted"] + summary["episodes"]["uncounted"]


def _utd_run(out: Path, actors: int) -> dict[str, dict[str, Any]]:
    proc = arl_run(out, f"service.actors={actors}", "arl.iterations=2", "arl.adversary_episodes=8",
                   "arl.protagonist_episodes=8", "protagonist.learning_starts=0", "adversary.learning_starts=0",
                   "protagonist.updates_per_step=2.0", "adversary.updates_per_step=0.5",
                   "service.max_lag_steps=48")
    check_complete_run(out, proc)
    return {role: learner_counters(out, role) for role in ("protagonist", "adversary")}


@pytest.mark.slow
def test_updates_per_transition_do_not_depend_on_the_number_of_actors(tmp_path: Path) -> None:
    one = _utd_run(tmp_path / "one", 1)
    three = _utd_run(tmp_path / "three", 3)
    for role, ups in (("protagonist", 2.0), ("adversary", 0.5)):
        ratios = []
        for counters in (one[role], three[role]):
            ratio = counters["updates"] / counters["ingested_own_phase"]
            ratios.append(ratio)
            assert ratio == pytest.approx(ups, rel=0.02, abs=1.0 / counters["ingested_own_phase"])
        print(f"{role}: updates per transition, 1 actor {ratios[0]:.4f}, 3 actors {ratios[1]:.4f}")
        assert ratios[0] == pytest.approx(ratios[1], rel=0.02)


@pytest.mark.slow
def sigkill(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)


def run_and_kill(out: Path, overrides: list[str], service: str, ready: Callable[[Status], bool],
                 config: Path = SMOKE, act: Callable[[int], None] = sigkill) -> subprocess.CompletedProcess[str]:
    """``arl run config`` (the smoke config) with ``overrides``; SIGKILL (or ``act`` on) the first process of
    ``service`` whose status makes ``ready`` true (asked as the read-only observer, as `arl status`); wait
    for the run."""
    args = [sys.executable, "-m", "common.cli", "run", str(config), "--out", str(out), "--quiet"]
    for item in overrides:
        args += ["--set", item]
    launcher = subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed = None
    try:
        deadline = time.monotonic() + 90
        while not (out / "config.yaml").is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        cfg = yaml.safe_load((out / "config.yaml").read_text())
        keys = RunKeys(cfg["service"]["run_id"])
        observer = load_service_config(out / "config.yaml").service.zenoh_client(None, "observer")
        with open_session(observer) as session:  # the run is secure: read-only, as `arl status`
            while killed is None and time.monotonic() < deadline:
                for st in query_status(session, keys, service, timeout_s=0.5):
                    if killed is None and ready(st):
                        act(int(st.info["pid"]))
                        killed = st
                time.sleep(0.05)
        assert killed is not None, f"no {service} process got going"
        text, _ = launcher.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            launcher.wait(timeout=30)
    return subprocess.CompletedProcess(args, launcher.returncode, text, "")


def test_an_actor_killed_mid_run_leaves_the_run_going_with_exact_counts(tmp_path: Path) -> None:
    proc = run_and_kill(tmp_path, ["service.actors=3", "arl.iterations=3", "arl.adversary_episodes=10",
                                   "arl.protagonist_episodes=10", "service.max_lag_steps=32"],
                        "actor", lambda st: st.process_id == "actor-1" and st.counters["steps"] > 20)
    summary = check_complete_run(tmp_path, proc)
    left = [m for m in metrics(tmp_path) if m["kind"] == "membership" and m["event"] == "leave"]
    assert any(m["process_id"] == "actor-1" for m in left)
    assert summary["episodes"]["duplicates"] == 0


def _start(module: str, cfg_path: Path, port: int, run_dir: Path, pid: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", module, "--config", str(cfg_path), "--connect",
                             f"tcp/127.0.0.1:{port}", "--run-dir", str(run_dir), "--id", pid],
                            cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _poisoned(data: bytes, good: bytes, bad: bytes) -> bytes:
    """``data`` with the one occurrence of ``good`` replaced by ``bad`` (NaN where the encoder refuses it)."""
    assert data.count(good) == 1
    return data.replace(good, bad)


@pytest.mark.slow
def test_malformed_messages_are_dropped_counted_and_crash_nothing(tmp_path: Path, router_port: int) -> None:
    import struct

    import numpy as np

    from common.messages import EpisodeReport, Status, TransitionBatch, encode

    cfg = yaml.safe_load(SMOKE.read_text())
    # Open mode: junk comes from an unauthenticated client of the test's own router (what an actor's
    # leaked credentials can still send is tests/test_attacks.py's).
    cfg["service"].update(run_id="junk", max_message_bytes=65536, insecure=True)
    cfg_path = tmp_path / "config.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    keys = RunKeys("junk")
    procs = {name: _start(f"services.{name}", cfg_path, router_port, tmp_path, name)
             for name in ("learner_protagonist", "learner_adversary", "coordinator")}

    def batch(obs_dim: int, reward: float = 0.0) -> TransitionBatch:
        n = 4
        return TransitionBatch(
            run_id="junk", role="protagonist", actor_id="evil", seq=0, iteration=0, phase="protagonist",
            episode_ids=np.zeros(n, np.int64), policy_versions=np.zeros(n, np.int64),
            obs=np.zeros((n, obs_dim), np.float32), actions=np.zeros((n, 2), np.float32),
            rewards=np.full(n, reward, np.float32), next_obs=np.zeros((n, obs_dim), np.float32),
            terminated=np.zeros(n, bool), truncated=np.zeros(n, bool))

    report = EpisodeReport(run_id="junk", actor_id="evil", episode_id=0, iteration=0, phase="adversary",
                           is_eval=False, start="train", start_index=-1, protagonist_return=1234.5,
                           adversary_return=0.0, success=False, terminated=False, adversary_steps=1,
                           protagonist_steps=1, adversary_version=0, protagonist_version=0, actor_steps=2)
    nan32, nan64 = struct.pack("<f", float("nan")), struct.pack(">d", float("nan"))
    junk_transitions = [
        b"\xc1 not msgpack",  # not_msgpack
        b"\x00" * 100_000,  # too_large: over the run's 64 KiB limit (Zenoh's own limit is higher)
        encode(batch(obs_dim=3)),  # bad_shape: the maze's observations have 2 numbers
        _poisoned(encode(batch(2, 1234.5)), struct.pack("<f", 1234.5) * 4, nan32 * 4),  # non_finite
        encode(report),  # unexpected_kind
    ]
    junk_episodes = [
        b"\x93\x01\x02\x03",  # bad_type: a list, not a map
        _poisoned(encode(report), struct.pack(">d", 1234.5), nan64),  # non_finite
        encode(Status(run_id="other", service="x", process_id="y", time=0.0, counters={}, dropped={}, info={})),
    ]
    try:
        with open_session(loopback_client_config(router_port)) as session:
            deadline = time.monotonic() + 60
            ready: set[str] = set()
            while len(ready) < 3 and time.monotonic() < deadline:  # every service answers its status
                ready = {st.service for st in query_status(session, keys, timeout_s=0.5)}
                time.sleep(0.2)
            assert len(ready) == 3, ready
            block = zenoh.CongestionControl.BLOCK  # the default for put, DROP, loses messages in a burst
            for data in junk_transitions:
                session.put(keys.transitions("protagonist", "evil"), data, congestion_control=block)
            for data in junk_episodes:
                session.put(keys.episodes("evil"), data, congestion_control=block)
            session.put(keys.transitions("protagonist", "mallory"), encode(batch(2)),  # actor_id is not the key's
                        congestion_control=block)
            expected_learner = {"not_msgpack", "too_large", "bad_shape", "non_finite", "unexpected_kind",
                                "wrong_sender"}
            expected_coordinator = {"bad_type", "non_finite", "wrong_run"}
            seen: dict[str, dict[str, int]] = {}
            while time.monotonic() < deadline:
                seen = {st.service: dict(st.dropped) for st in query_status(session, keys, timeout_s=0.5)}
                if (expected_learner <= set(seen.get("learner_protagonist", {}))
                        and expected_coordinator <= set(seen.get("coordinator", {}))):
                    break
                time.sleep(0.2)
            assert expected_learner <= set(seen["learner_protagonist"]), seen
            assert expected_coordinator <= set(seen["coordinator"]), seen
            assert all(v == 1 for v in seen["learner_protagonist"].values()), seen
            assert all(p.poll() is None for p in procs.values())  # nothing crashed
            coordinator = next(st for st in query_status(session, keys, "coordinator", timeout_s=1.0))
            assert coordinator.counters["episodes_received"] == 0  # no junk was counted
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        codes = {name: p.wait(timeout=30) for name, p in procs.items()}
    assert codes == {name: 0 for name in procs}


def test_a_learner_answers_a_status_query_that_comes_before_its_loop_has_begun(tmp_path: Path,
                                                                               router_port: int) -> None:
    """Its status queryable is up before its late-join query for the phase; held unanswered here, that
    query keeps the learner there (for its 1 s timeout) while a status query asks: it must be answered."""
    import threading

    cfg = yaml.safe_load(SMOKE.read_text())
    cfg["service"].update(run_id="early", insecure=True)  # the test's router is an open one
    cfg_path = tmp_path / "config.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    keys = RunKeys("early")
    held: list[zenoh.Query] = []
    asked = threading.Event()

    def on_phase_query(query: zenoh.Query) -> None:  # no reply yet: the query stays open while it is held
        held.append(query)
        asked.set()

    with open_session(loopback_client_config(router_port)) as session:
        session.declare_queryable(keys.phase, on_phase_query)
        proc = _start("services.learner_protagonist", cfg_path, router_port, tmp_path, "early")
        try:
            assert asked.wait(90), "the learner never asked for the phase"
            statuses = query_status(session, keys, "learner_protagonist", timeout_s=0.5)
            held.clear()
        finally:
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=30)
    assert [st.process_id for st in statuses] == ["early"]
    assert statuses[0].counters["updates_per_s"] == 0.0 and statuses[0].counters["updates"] == 0
    assert code == 0


@pytest.mark.parametrize("service", ["actor", "coordinator", "learner_protagonist", "learner_adversary"])
def test_a_service_with_no_router_says_so_in_one_line_and_exits_non_zero(tmp_path: Path, port: int,
                                                                          service: str) -> None:
    where = f"tcp/127.0.0.1:{port}"  # nobody listens there
    out = subprocess.run([sys.executable, "-m", f"services.{service}", "--config", str(SMOKE), "--connect", where,
                          "--run-dir", str(tmp_path), "--id", service,
                          "--set", "service.zenoh.connect_timeout_ms=500", "--set", "service.insecure=true"],
                         cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert out.returncode != 0
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{service}: ") and where in lines[0], out.stderr
    assert "Traceback" not in out.stderr and ".rs:" not in lines[0], out.stderr


def test_arl_status_with_no_router_says_so_in_one_line(port: int) -> None:
    where = f"tcp/127.0.0.1:{port}"  # nobody listens there
    out = subprocess.run([sys.executable, "-m", "common.cli", "status", str(SMOKE), "--connect", where,
                          "--set", "service.insecure=true"],
                         cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode != 0
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("arl: ") and where in lines[0], out.stderr


def test_a_router_whose_port_is_taken_says_so_in_one_line_and_exits_non_zero() -> None:
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        where = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        out = subprocess.run([sys.executable, "-m", "services.router", "--listen", where],
                             cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode != 0
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("router: ") and where in lines[0], out.stderr


def test_arl_status_takes_the_same_overrides_as_arl_run(tmp_path: Path, router_port: int) -> None:
    """Pointed at a config file, ``arl status`` asks for the run that ``--set`` makes of it (its run id)."""
    where = f"tcp/127.0.0.1:{router_port}"
    actor = subprocess.Popen([sys.executable, "-m", "services.actor", "--config", str(SMOKE), "--connect", where,
                              "--run-dir", str(tmp_path), "--id", "actor-renamed", "--set", "service.run_id=renamed",
                              "--set", "service.insecure=true"],  # the test's router is an open one
                             cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def arl_status(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "common.cli", "status", str(SMOKE), "--connect", where,
                               "--set", "service.insecure=true", *args],
                              cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=60)

    try:
        deadline = time.monotonic() + 60
        while True:
            found = arl_status("--set", "service.run_id=renamed", "--json")
            if found.returncode != 1 or time.monotonic() > deadline:  # 1: nobody answered (yet)
                break
            time.sleep(0.5)
        other = arl_status()
    finally:
        actor.send_signal(signal.SIGTERM)
        actor.wait(timeout=30)
    assert found.returncode == 0, found.stdout + found.stderr
    assert [json.loads(line)["process_id"] for line in found.stdout.splitlines()] == ["actor-renamed"]
    assert other.returncode == 1 and "no process of run 'smoke' answered" in other.stdout


def test_the_actor_does_not_import_torch() -> None:
    code = ("import sys; import services.actor.loop, services.actor.__main__; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_env(), capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


@pytest.mark.slow
def test_ctrl_c_stops_every_process_and_arl_status_reads_a_running_run(tmp_path: Path) -> None:
    args = [sys.executable, "-m", "common.cli", "run", str(SMOKE), "--out", str(tmp_path), "--quiet",
            "--set", "arl.iterations=1000"]
    launcher = subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        status = None
        while time.monotonic() < deadline:
            if (tmp_path / "config.yaml").is_file():
                status = subprocess.run([sys.executable, "-m", "common.cli", "status", str(tmp_path)], cwd=ROOT,
                                        env=_env(), capture_output=True, text=True, timeout=60)
                running = all(name in status.stdout for name in ("learner_protagonist", "actor-1", "coordinator"))
                running = running and "episodes 0/" not in status.stdout
                if status.returncode == 0 and running:
                    break
            time.sleep(0.5)
        assert status is not None and status.returncode == 0, status
        assert "coordinator" in status.stdout and "actor-1" in status.stdout, status.stdout
        launcher.send_signal(signal.SIGINT)
        out, _ = launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait(timeout=10)
    assert launcher.returncode == 130, out
    cfg = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert processes_of(cfg["service"]["router_port"]) == []
    for log in (tmp_path / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(), log
    assert current_checkpoint(tmp_path, "protagonist").has("agent.npz")  # written at the clean stop
    state = json.loads((tmp_path / "coordinator_state.json").read_text())
    assert state["totals"]["counted"] > 0


class Stepping:
    """A ``ready`` for :func:`run_with_router_restart`: true once ``actor_id``'s step count (its status, read
    as `arl status` does, as the observer) has moved between two looks in ``phase``: it is inside an
    episode. A context manager: it closes its session."""

    def __init__(self, actor_id: str, phase: str) -> None:
        self.actor_id, self.phase = actor_id, phase
        self.session: zenoh.Session | None = None
        self.before: float | None = None

    def __call__(self, out: Path) -> bool:
        svc = load_service_config(out / "config.yaml").service
        if self.session is None:
            self.session = open_session(svc.zenoh_client(None, "observer"))
        for st in query_status(self.session, RunKeys(svc.run_id), "actor", timeout_s=0.3):
            if st.process_id == self.actor_id and st.info.get("phase") == self.phase:
                steps, before = st.counters["steps"], self.before
                self.before = steps
                return before is not None and steps > before
        return False

    def __enter__(self) -> Stepping:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.session is not None:
            self.session.close()


def run_with_router_restart(out: Path, config: Path, overrides: list[str], counted: int,
                            outage_s: float = 1.0, phases: tuple[str, ...] = (),
                            in_phase: int = 0, ready: Callable[[Path], bool] | None = None,
                            outages: int = 1) -> subprocess.CompletedProcess[str]:
    """``arl run config`` with ``overrides``; once the coordinator has counted ``counted`` episodes (and,
    with ``phases``, its clock is in one of them with ``in_phase`` episodes counted in it; and ``ready(out)``
    is true when given), SIGKILL the run's router and start it again ``outage_s`` later (the same command
    line: the run's config, so its credentials and access control); ``outages`` times (each at least 3 s
    after the last, while the run goes on); wait for the run."""
    args = [sys.executable, "-m", "common.cli", "run", str(config), "--out", str(out), "--quiet"]
    for item in overrides:
        args += ["--set", item]
    launcher = subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    router = None
    state = out / "coordinator_state.json"

    def due() -> bool:
        try:
            now = json.loads(state.read_text())
        except (OSError, ValueError):
            return False  # not written yet
        return now["totals"]["counted"] >= counted and (
            not phases or (now["clock"]["phase"] in phases and now["clock"]["episodes_in_phase"] >= in_phase)
        ) and (ready is None or ready(out))

    try:
        for k in range(outages):
            deadline = time.monotonic() + 90
            while launcher.poll() is None and time.monotonic() < deadline and not due():
                time.sleep(0.02)
            if launcher.poll() is not None:
                assert k > 0, "the run ended before the router was killed"
                break
            port = yaml.safe_load((out / "config.yaml").read_text())["service"]["router_port"]
            old = [int(line.split(":")[0]) for line in processes_of(port) if "services.router" in line]
            assert len(old) == 1
            argv = (Path("/proc") / str(old[0]) / "cmdline").read_bytes().split(b"\0")[:-1]
            os.kill(old[0], signal.SIGKILL)
            time.sleep(outage_s)
            router = subprocess.Popen([a.decode() for a in argv], cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL)
            time.sleep(3.0)
        text, _ = launcher.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            launcher.wait(timeout=30)
        if router is not None:
            router.terminate()
            router.wait(timeout=30)
    return subprocess.CompletedProcess(args, launcher.returncode, text, "")


@pytest.mark.slow
def test_a_router_restart_mid_run_leaves_exact_counts_and_loses_no_transition(tmp_path: Path) -> None:
    """Every session drops and reconnects (every liveliness token flaps): the run goes on, counts exact,
    and every transition sent is in its learner's replay once (whatever the outage lost was sent again)."""
    proc = run_with_router_restart(tmp_path, SMOKE, ["arl.iterations=4", "arl.adversary_episodes=12",
                                                     "arl.protagonist_episodes=12", "service.max_lag_steps=32"], 10)
    summary = check_complete_run(tmp_path, proc, tickets=False)  # a ticket given up in the flap may run twice
    left = [m for m in metrics(tmp_path) if m["kind"] == "membership" and m["event"] == "leave"]
    assert {m["process_id"] for m in left} >= {"actor-0", "actor-1"}  # the flap happened
    assert summary["episodes"]["duplicates"] == 0
    check_replay_exactly_once(tmp_path)  # (tests/test_faults.py makes sure batches are lost, and resent)


@pytest.mark.slow
def test_services_stop_when_the_launcher_is_killed(tmp_path: Path) -> None:
    """SIGKILL gives ``arl run`` no chance to stop anything: its services must notice on their own."""
    args = [sys.executable, "-m", "common.cli", "run", str(SMOKE), "--out", str(tmp_path), "--quiet",
            "--set", "arl.iterations=1000"]
    launcher = subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 90
        while not (tmp_path / "coordinator_state.json").is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert (tmp_path / "coordinator_state.json").is_file(), "the run never started"
        port = yaml.safe_load((tmp_path / "config.yaml").read_text())["service"]["router_port"]
        assert len(processes_of(port)) >= 5  # router, coordinator, two learners, actors
        launcher.kill()
        launcher.wait(timeout=10)
        left = processes_of(port)
        deadline = time.monotonic() + 60
        while left and time.monotonic() < deadline:
            time.sleep(0.5)
            left = processes_of(port)
        assert left == []
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait(timeout=10)
        for line in processes_of(port) if "port" in locals() else []:
            os.kill(int(line.split(":")[0]), signal.SIGKILL)  # never leave orphans behind, even on failure
    for log in (tmp_path / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(), log


@pytest.mark.slow
def test_a_stopped_run_resumes_where_it_stood_with_exact_counts(tmp_path: Path) -> None:
    overrides = ["arl.iterations=3", "arl.adversary_episodes=12", "arl.protagonist_episodes=12",
                 "service.max_lag_steps=32", "service.envs_per_actor=2"]
    args = [sys.executable, "-m", "common.cli", "run", str(SMOKE), "--out", str(tmp_path), "--quiet"]
    for item in overrides:
        args += ["--set", item]
    launcher = subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    state_path = tmp_path / "coordinator_state.json"
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:  # stop it inside its first iteration's protagonist phase
            if state_path.is_file() and json.loads(state_path.read_text())["clock"]["phase"] == "protagonist":
                break
            time.sleep(0.02)
        launcher.send_signal(signal.SIGINT)
        out, _ = launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait(timeout=10)
    assert launcher.returncode == 130, out
    stopped = json.loads(state_path.read_text())
    assert stopped["clock"]["phase"] != "done" and not (tmp_path / "summary.json").exists()
    proc = arl_run(tmp_path, *overrides)
    # Counts stay exact; an episode past its quota may be received across the stop (seen once: 1).
    check_complete_run(tmp_path, proc, tickets=False)
    coordinator_log = (tmp_path / "logs" / "coordinator.log").read_text()
    where = stopped["clock"]
    assert f"resumed: iteration {where['iteration']}, phase {where['phase']}" in coordinator_log


def test_service_config_rejects_unknown_keys_and_lists_every_error(tmp_path: Path) -> None:
    from common.config import ConfigError
    from common.service_config import ServiceConfig, load_service_config

    data = yaml.safe_load(SMOKE.read_text())
    data["service"].update(actors=-1, bogus=1, run_id="no/slash", max_lag_steps=-1)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as info:
        load_service_config(path)
    assert any(e.startswith("service.bogus: unknown key") for e in info.value.errors)
    data["service"].pop("bogus")
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as info:
        load_service_config(path)
    text = "\n".join(info.value.errors)
    for key in ("service.actors", "service.run_id", "service.max_lag_steps"):
        assert key in text, text
    del data["service"]
    path.write_text(yaml.safe_dump(data))
    assert load_service_config(path).service == ServiceConfig()  # no section: the defaults


def test_the_default_process_id_seen_from_outside_is_the_process_own_and_holds_its_start_time() -> None:
    """The healthcheck derives a service's id from its pid; a restarted container (same host, same pid)
    must still get a new id, or its episode ids (from 0 again) would be dropped as duplicates."""
    from services.runtime import default_process_id

    code = ("import os, sys, time; from services.runtime import default_process_id; "
            "print(default_process_id('actor', os.getpid()), flush=True); sys.stdin.read()")
    child = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=_env(), stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        own = child.stdout.readline().strip()
        seen = default_process_id("actor", child.pid)
    finally:
        child.communicate("", timeout=30)
    assert own == seen
    host = os.uname().nodename.split(".")[0]
    assert own.startswith(f"actor-{host}-{child.pid}-") and own.rsplit("-", 1)[1].isdigit()
