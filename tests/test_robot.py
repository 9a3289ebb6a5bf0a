"""Robots (docs/robot.md): the driver protocol, the safety layer, the simulated robot as a real process on a
real Zenoh router (with the run's credentials and access control), and a mixed run of sim and hardware actors."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml

from common.kinematics import ArmKinematics
from common.messages import DecodeError, EncodeError
from common.robot_protocol import (
    EStop,
    JointCommand,
    JointState,
    ResetConfirm,
    decode_robot,
    encode_robot,
)
from common.safety import SafetyLayer
from common.service_config import RobotConfig, load_service_config
from services.robot_sim.rig import ROBOT, Rig, hardware_env

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "robot-smoke.yaml"


# --- the protocol ---------------------------------------------------------------------------------------------
def test_joint_state_round_trips_and_hostile_bytes_are_dropped_with_a_reason() -> None:
    js = JointState(robot_id="r1", seq=3, time=1.5, positions=(0.1,) * 7, velocities=(0.0,) * 7, command_seq=-1,
                    state="ready")
    data = encode_robot(js)
    assert decode_robot(data, JointState) == js
    import msgpack

    wire = msgpack.unpackb(data)

    def reason(obj: object, kind: type = JointState) -> str:
        with pytest.raises(DecodeError) as err:
            decode_robot(msgpack.packb(obj) if not isinstance(obj, bytes) else obj, kind)
        return err.value.reason

    assert reason({**wire, "extra": 1}) == "unknown_field"
    assert reason({k: v for k, v in wire.items() if k != "seq"}) == "missing_field"
    assert reason({**wire, "schema": 2}) == "bad_version"
    assert reason({**wire, "state": "flying"}) == "bad_value"
    assert reason({**wire, "positions": [float("nan")] * 7}) == "non_finite"
    assert reason({**wire, "velocities": [0.0] * 6}) == "bad_shape"
    assert reason({**wire, "robot_id": "a/b"}) == "bad_value"
    assert reason(data, JointCommand) == "unexpected_kind"
    assert reason(data[:-3]) == "not_msgpack"
    assert reason(b"\x00" * 20000) == "too_large"
    with pytest.raises(EncodeError):
        encode_robot(JointCommand(robot_id="r1", seq=0, time=1.0, deadline=2.0, positions=(float("inf"),) * 7))


# --- the safety layer -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def kinematics() -> Iterator[ArmKinematics]:
    kin = ArmKinematics()
    yield kin
    kin.close()


def test_no_command_ever_leaves_the_limits_over_many_random_policies(kinematics: ArmKinematics) -> None:
    """Property: 200 random policies x 100 steps (uniform, huge, biased, NaN-sprinkled actions), the arm
    following each sent target with noise: every target sent satisfies every limit."""
    from common.envs.disentangle import load_starts

    cfg = RobotConfig()
    safety = SafetyLayer(cfg, kinematics)
    starts = load_starts().train
    rng = np.random.default_rng(0)
    sent = stopped = 0
    for policy in range(200):
        scale = [1.0, 10.0, 1e6][policy % 3]
        bias = rng.uniform(-1, 1, 7) * (policy % 2)
        measured = np.array(starts[policy % len(starts)])
        previous = safety.start_target(measured)
        for _ in range(100):
            a = rng.uniform(-1, 1, 7) * scale + bias * scale
            if rng.random() < 0.02:
                a[rng.integers(7)] = np.nan if rng.random() < 0.5 else np.inf
            f = safety.filter(previous + a * 0.02, previous, measured)
            if f.stop:
                stopped += 1
                assert "non_finite" in f.events
                break
            assert safety.within(f.target, previous, measured), (policy, f)
            sent += 1
            previous = f.target
            measured = f.target + rng.normal(0, 1e-4, 7)
    assert sent > 5_000 and stopped > 10
    c = safety.counts
    assert c["step_clamped"] > 0 and c["joint_limit"] > 0 and c["workspace"] > 0 and c["non_finite"] == stopped


# --- real processes -------------------------------------------------------------------------------------------
def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(tmp_path, auto_confirm_s=0.05, stale_state_s=0.3)
    try:
        yield r
    finally:
        r.close()


def test_watchdog_both_ways_and_the_robot_holds_within_a_period_when_the_router_dies(rig: Rig) -> None:
    stop = threading.Event()
    lines: list[str] = []
    session = rig.session("hardware_actor")
    try:
        env = hardware_env(rig, session, stop, lines)
        _, info = env.reset(seed=0)
        assert info["start"].startswith("train/")
        # Driver's watchdog: a few commands, then silence -> it holds
        for _ in range(3):
            env.step(np.zeros(7))
        time.sleep(0.3)
        hold = re.findall(r"watchdog: hold at ([\d.]+): no valid command for ([\d.]+) ms", rig.log())
        assert hold, rig.log()
        period_ms = 1000 * rig.cfg.service.robot.period_s
        limit_ms = period_ms + 1000 * rig.cfg.service.robot.watchdog_margin_s
        assert limit_ms < float(hold[-1][1]) <= limit_ms + period_ms + 15, hold  # the first tick past the limit
        # Router killed mid-episode: the actor's episode ends (stale), the driver holds
        env.reset(seed=1)
        env.step(np.zeros(7))
        rig.router.send_signal(signal.SIGKILL)
        rig.router.wait(timeout=10)
        killed = time.time()
        out = env.step(np.full(7, 0.5))
        assert out[3] and out[4]["stop_reason"] == "stale_state"
        assert env.stops["stale_state"] == 1
        time.sleep(0.5)
        holds = [(float(t), float(gap)) for t, gap in
                 re.findall(r"watchdog: hold at ([\d.]+): no valid command for ([\d.]+) ms", rig.log())]
        after = [h for h in holds if h[0] > killed - 0.1]
        assert after, rig.log()
        gap = after[0][1]
        assert gap <= limit_ms + period_ms + 15  # held within one control period of the watchdog's limit
        rest = re.findall(r"at rest at ([\d.]+), ([\d.]+) ms after the hold", rig.log())
        assert rest and float(rest[-1][1]) <= period_ms + 1, rest  # at rest by the next period at the latest
        assert rig.robot.poll() is None  # the driver lives on without its router
    finally:
        session.close()


def test_estop_is_latched_until_the_operator_releases_it(rig: Rig) -> None:
    stop = threading.Event()
    lines: list[str] = []
    session = rig.session("hardware_actor")
    operator = rig.session("operator")
    try:
        env = hardware_env(rig, session, stop, lines)
        env.reset(seed=0)
        cli = [sys.executable, "-m", "common.cli", "estop", str(rig.config_path), "--connect", rig.endpoint]
        engaged = subprocess.run([*cli, "--reason", "test"], cwd=ROOT, env=_env(), capture_output=True, text=True,
                                 timeout=60)
        assert engaged.returncode == 0, engaged.stdout + engaged.stderr
        assert f"robot {ROBOT}: estop" in engaged.stdout
        before = env.link.state
        assert before is not None and before.state == "estop"
        out = env.step(np.full(7, 1.0))
        assert out[3] and out[4]["stop_reason"] == "estop"
        # a release on the engage key (anyone may publish there) does not release it
        operator.put(rig.keys.estop_engage, encode_robot(EStop(source="x", time=time.time(), engaged=False,
                                                               reason="sneaky")))
        # nor does a confirmation, nor time
        operator.put(rig.keys.robot(ROBOT, "confirm"),
                     encode_robot(ResetConfirm(robot_id=ROBOT, reset_seq=env.link.status.reset_seq,  # type: ignore[union-attr]
                                               time=time.time(), operator="x")))
        time.sleep(1.0)
        st = env.link.state
        assert st is not None and st.state == "estop"
        assert np.allclose(st.positions, before.positions, atol=1e-3)  # it held (noise 1e-4)
        released = subprocess.run([*cli, "--release"], cwd=ROOT, env=_env(), capture_output=True, text=True,
                                  timeout=60)
        assert released.returncode == 0, released.stdout + released.stderr
        assert f"robot {ROBOT}: idle" in released.stdout
        env.reset(seed=2)  # a reset is needed, and works, after the release
        assert env.step(np.zeros(7))[4].get("stop_reason") is None
        counters = env.link.status.counters  # type: ignore[union-attr]
        assert counters["estops"] >= 1 and counters.get("dropped_bad_value", 0) >= 1
        assert counters.get("dropped_refused_state", 0) >= 1  # the command during the e-stop
    finally:
        operator.close()
        session.close()


def test_nan_and_huge_actions_are_stopped_or_clamped_and_counted(rig: Rig) -> None:
    stop = threading.Event()
    lines: list[str] = []
    session = rig.session("hardware_actor")
    try:
        env = hardware_env(rig, session, stop, lines)
        obs, _ = env.reset(seed=0)
        obs2, *_ = env.step(np.full(7, 1e9))
        assert env.safety.counts["step_clamped"] == 1
        assert np.max(np.abs(obs2 - obs)) < 0.02 + 1e-3  # one step of at most max_step_rad (plus noise)
        out = env.step(np.array([np.nan] + [0.0] * 6))
        assert out[3] and out[4]["stop_reason"] == "non_finite_action" and env.safety.counts["non_finite"] == 1
        assert any("safety: step_clamped" in line for line in lines)
    finally:
        session.close()


def test_a_mixed_run_of_a_sim_and_a_hardware_actor_counts_exactly_with_provenance(tmp_path: Path) -> None:
    out = tmp_path / "run"
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "common.cli", "run", str(SMOKE), "--out", str(out), "--quiet"],
                          cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=240)
    took = time.monotonic() - t0
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"] == {"0/adversary": 2, "0/protagonist": 4, "1/adversary": 2, "1/protagonist": 4}
    prov = summary["provenance"]
    assert prov["sim"] + prov["hardware"] == 12 and prov["hardware"] >= 1
    # each actor is a principal of its own (docs/reliability.md)
    assert "authenticates as hardware_actor.hw-actor-0" in (out / "logs" / "hw-actor-0.log").read_text()
    episodes = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()
                if json.loads(line)["kind"] == "episode"]
    counted = [e for e in episodes if e["counted"]]
    assert len(counted) == 12
    for e in counted:
        if e["actor_id"] == "hw-actor-0":
            assert (e["actor_kind"], e["robot_id"], e["phase"], e["adversary_steps"]) == \
                ("hardware", "iiwa-sim-0", "protagonist", 0)
        else:
            assert (e["actor_kind"], e["robot_id"]) == ("sim", "")
    assert sum(e["actor_kind"] == "hardware" for e in counted) == prov["hardware"]
    # evaluation: the sim round by the sim actor alone; the robot's own 2 episodes from the training starts, apart
    final = json.loads((out / "evaluations.json").read_text())[-1]
    assert final["actors"] == {"actor-0": 4} and final["starts"] == 4
    hw_eval = json.loads((out / "hardware_evaluations.json").read_text())
    assert [e["start"] for e in hw_eval] == ["train/0", "train/1"]
    assert {e["robot_id"] for e in hw_eval} == {"iiwa-sim-0"}
    assert summary["hardware_eval"]["episodes"] == 2
    log = (out / "logs" / "robot.log").read_text()
    assert "ready: 50 Hz" in log and "resets" in log
    print(f"robot-smoke: {took:.1f} s, provenance {prov}")


def test_operator_flow_end_to_end_through_the_consoles_interface(tmp_path: Path) -> None:
    """No stand-in operator: every reset waits for the person, whom the test plays through the very loop
    the terminal runs (`run_console`), answering each prompt with Enter."""
    from common.envs.disentangle import load_starts
    from services.operator import OperatorConsole, run_console

    rig = Rig(tmp_path, stale_state_s=0.3)
    session = rig.session("hardware_actor")
    operator = rig.session("operator")
    stop = threading.Event()
    asked: list[tuple[str, str, tuple[float, ...]]] = []
    shown: list[str] = []
    try:
        env = hardware_env(rig, session, stop, [])

        def read(text: str) -> str:  # the person reads the prompt, does it, presses Enter
            st = env.link.state
            assert st is not None
            asked.append((text, st.state, st.positions))
            return ""

        console = OperatorConsole(operator, rig.keys, "test-operator")
        ui = threading.Thread(target=run_console, args=(console, read, shown.append, stop), daemon=True)
        ui.start()
        _, info = env.reset(seed=0)
        text, state, positions = asked[0]
        assert text == f"robot {ROBOT}: entangle the S at start {info['start']}, then press Enter"
        assert state == "awaiting_operator"  # the scripted reset got there first
        k = int(info["start"].split("/")[1])
        assert np.allclose(positions, load_starts().train[k], atol=1e-3)
        # a random policy collides within a few steps: a protective stop, cleared only by the person
        rng = np.random.default_rng(0)
        for _ in range(300):
            out = env.step(rng.uniform(-1, 1, 7))
            if out[4].get("stop_reason") == "protective_stop":
                break
            if out[2] or out[3]:
                env.reset(seed=int(rng.integers(100)))
        else:
            raise AssertionError("no protective stop in 300 random steps")
        env.reset(seed=5)  # waits for the person to clear the stop, then for the next start
        texts = [a[0] for a in asked]
        assert f"robot {ROBOT}: protective stop (collision): clear it, then press Enter" in texts
        assert texts[-1].startswith(f"robot {ROBOT}: entangle the S at start train/")
        assert any("protective_stop" in line for line in shown) and any("ready" in line for line in shown)
        assert "protective stop cleared by test-operator" in rig.log()
    finally:
        stop.set()
        operator.close()
        session.close()
        rig.close()


def test_the_driver_drops_and_counts_every_command_it_must_not_apply() -> None:
    """The simulated driver's state machine tick by tick: a command that is late, out of order, outside
    the joint limits, too far for one period, for another robot, or sent before the robot is ready is
    dropped under its reason, and the arm does not move."""
    from common.envs.disentangle import Disentangle
    from services.robot_sim.driver import Inbox, SimRobot

    env = Disentangle()
    try:
        cfg = RobotConfig(auto_confirm_s=0.0)
        robot = SimRobot(cfg, "r1", env, lambda line: None)
        inbox = Inbox()
        clock = [100.0]

        def tick() -> JointState:
            clock[0] += cfg.period_s
            return robot.tick(clock[0], 1000.0 + clock[0], inbox)

        q0 = robot.q.copy()

        def command(seq: int, positions: np.ndarray, robot_id: str = "r1", deadline: float = 1e6) -> None:
            inbox.commands.append((0.0, JointCommand(robot_id=robot_id, seq=seq, time=1.0, deadline=deadline,
                                                     positions=tuple(positions.tolist()))))

        command(1, q0 + 0.01)  # idle: not ready yet
        tick()
        assert robot.drops["refused_state"] == 1 and np.array_equal(robot.q, q0)
        from common.robot_protocol import ResetRequest

        inbox.resets.append(ResetRequest(robot_id="r1", seq=5, time=1.0, positions=tuple(q0.tolist()), label="x",
                                         operator_prompt="confirm"))
        for _ in range(3):
            tick()
        assert robot.state == "ready", (robot.state, robot.reason)
        command(10, q0 + 0.01)
        tick()
        assert robot.state == "moving" and robot.counters["commands_applied"] == 1
        moved = robot.q.copy()
        command(10, q0 + 0.02)  # a repeat
        command(9, q0 + 0.02)  # older
        command(11, q0 + 0.02, deadline=1.0)  # late
        command(12, q0 + 0.2)  # too far for one period (2 periods at max_velocity: 0.06 rad)
        command(13, np.full(7, 10.0))  # outside the joint limits
        command(14, q0 + 0.02, robot_id="r2")  # another robot's
        tick()
        assert dict(robot.drops.snapshot()) == {"refused_state": 1, "out_of_order": 2, "late": 1, "too_far": 1,
                                                "outside_limits": 1, "wrong_robot": 1}
        assert np.allclose(robot.q, moved)  # still at the last valid target
    finally:
        env.close()


def test_service_actors_may_be_zero_and_the_robot_section_is_checked() -> None:
    from common.config import ConfigError

    assert load_service_config(SMOKE, ["service.actors=0"]).service.actors == 0  # all actors external
    with pytest.raises(ConfigError) as info:
        load_service_config(SMOKE, ["service.robot.hardware_actors=2", "service.robot.phases=[evaluation]",
                                    "service.robot.workspace_low=[1, 1, 1]"])
    text = "\n".join(info.value.errors)
    for key in ("service.robot.hardware_actors", "service.robot.phases", "service.robot.workspace_low"):
        assert key in text, text


def _check_robot_run(out: Path, proc: subprocess.CompletedProcess[str]) -> list[dict[str, object]]:
    """A robot-smoke run completed with exact counts, and every transition any actor (the hardware one
    too) sent is in its learner's replay once. Returns the counted episodes."""
    from tests.test_service import check_replay_exactly_once

    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    arl = yaml.safe_load((out / "config.yaml").read_text())["arl"]
    expected = {f"{i}/{phase}": arl[f"{phase}_episodes"] for i in range(arl["iterations"])
                for phase in ("adversary", "protagonist")}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"] == expected
    counted = [m for m in (json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines())
               if m["kind"] == "episode" and m["counted"]]
    assert len(counted) == sum(expected.values()) and summary["episodes"]["duplicates"] == 0
    check_replay_exactly_once(out)
    return counted


def test_a_router_killed_mid_episode_of_a_hardware_actor_loses_nothing_it_collected(tmp_path: Path) -> None:
    """The router SIGKILLed while the hardware actor steps a protagonist episode on the simulated robot (its
    step count moving, read from its status as `arl status` does), and started again 1.5 s later: the
    episode ends (flagged ``stale_state``: the robot's state comes over the router), its transitions go out
    while the router is gone, and the actor sends them again once its learner's status shows them missing.
    The run completes with exact counts, and the replay holds every transition the hardware actor (and
    the sim one) sent, once, no seq gap left. (The robot holding within a control period when the router
    dies: test_watchdog_both_ways_and_the_robot_holds_within_a_period_when_the_router_dies.) 4 iterations:
    since an actor gets its next ticket with its report, the sim actor runs most of a phase's episodes, and
    in 2 iterations the hardware actor's protagonist episodes (0.4 s each) were once all over before the
    status polling saw one step."""
    from tests.test_service import Stepping, resent, run_with_router_restart

    out = tmp_path / "run"
    with Stepping("hw-actor-0", "protagonist") as stepping:
        proc = run_with_router_restart(out, SMOKE, ["arl.iterations=4"], 2, outage_s=1.5, phases=("protagonist",),
                                       ready=stepping)
    _check_robot_run(out, proc)
    hw_log = (out / "logs" / "hw-actor-0.log").read_text()
    assert "stale_state" in hw_log, hw_log[-3000:]  # the link loss ended its episode
    assert re.search(r"hw-actor-0: resent \d+ batches lost in transit", hw_log), hw_log[-3000:]
    assert resent(out, "restart") == 0  # no learner restarted


def test_the_hardware_actors_episodes_survive_a_learner_restart(tmp_path: Path) -> None:
    """The protagonist learner SIGKILLed once it has ingested hardware transitions (the hardware actor runs
    protagonist episodes only), restarted by `arl run`: counts exact, and its replay holds each counted
    hardware episode's transitions once (with every other transition sent)."""
    from common.messages import Status
    from tests.test_service import resent, run_and_kill

    def ready(st: Status) -> bool:
        return "hw-actor-0" in st.info["ingested_by_actor"] and st.counters["ingested"] > 20

    out = tmp_path / "run"
    # 4 iterations, so that the run goes on well after the kill: an actor that exits (at `done`) before the
    # learner is back cannot send it what it lost (docs/reliability.md, still open)
    proc = run_and_kill(out, ["arl.iterations=4"], "learner_protagonist", ready, config=SMOKE)
    counted = _check_robot_run(out, proc)
    restarts = [json.loads(line) for line in (out / "restarts.jsonl").read_text().splitlines()]
    assert [(r["service"], r["exit_code"]) for r in restarts] == [("learner_protagonist", -signal.SIGKILL)]
    hardware = [e for e in counted if e["actor_kind"] == "hardware"]
    assert hardware, "no hardware episode counted"
    assert resent(out, "restart") > 0, "no actor sent anything again: the kill lost nothing to recover"
