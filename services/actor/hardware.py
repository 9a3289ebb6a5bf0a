"""The hardware actor's env: ``arl/Disentangle-v0`` on a robot, through the driver protocol and the safety layer.

:class:`RobotLink` is the actor's end of the driver protocol (docs/robot.md) on the actor's own Zenoh
session; :class:`HardwareEnv` is a gymnasium env with the simulated task's spaces, starts and reward
(eq. (6), computed from the measured joints by forward kinematics), whose ``step`` sends one safe joint
command and returns the driver's next joint state: one step per control period, on the wall clock.

What ends an episode early, flagged in ``info["stop_reason"]`` (and the episode report's
``stop_reason``): ``stale_state`` (no joint state answering the command within ``stale_state_s``: the
link or the driver is gone; the driver's own watchdog holds the arm), ``protective_stop`` (terminal,
with the collision penalty, like a collision in simulation), ``estop``, ``driver_state`` (the driver is
in a state that does not take commands), ``non_finite_action`` (refused by the safety layer).
"""

from __future__ import annotations

import functools
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import zenoh
from gymnasium import spaces

from common.config import parse
from common.envs.disentangle import N_JOINTS, DisentangleConfig, load_starts
from common.envs.starts import EVAL, TRAIN, start_from_options
from common.keys import RunKeys
from common.kinematics import ArmKinematics
from common.messages import DropCounter
from common.robot_protocol import (
    DriverStatus,
    HardwareUnavailableError,
    JointCommand,
    JointState,
    ResetRequest,
    decode_robot_or_drop,
    encode_robot,
)
from common.safety import SafetyLayer
from common.service_config import RobotConfig


class RobotLink:
    """The newest joint state and driver status of one robot, and the commands and resets sent to it."""

    def __init__(self, session: zenoh.Session, keys: RunKeys, robot_id: str, drops: DropCounter) -> None:
        self.robot_id = robot_id
        self.drops = drops
        self.cond = threading.Condition()
        self.state: JointState | None = None
        self.state_at = 0.0
        self.status: DriverStatus | None = None
        # seqs from the wall clock: strictly increasing across restarts of this actor, as the driver wants
        self._seq = time.time_ns() // 1000
        session.declare_subscriber(keys.robot(robot_id, "state"), self._on_state)
        session.declare_subscriber(keys.robot(robot_id, "driver_status"), self._on_status)
        self._command = session.declare_publisher(keys.robot(robot_id, "command"),
                                                  congestion_control=zenoh.CongestionControl.DROP,
                                                  priority=zenoh.Priority.REAL_TIME, express=True)
        self._reset = session.declare_publisher(keys.robot(robot_id, "reset"),
                                                congestion_control=zenoh.CongestionControl.BLOCK)

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = decode_robot_or_drop(sample.payload.to_bytes(), JointState, self.drops)
        if msg is None:
            return
        if msg.robot_id != self.robot_id or len(msg.positions) != N_JOINTS:
            self.drops.add("wrong_robot" if msg.robot_id != self.robot_id else "bad_shape")
            return
        with self.cond:
            if self.state is None or msg.seq > self.state.seq or msg.seq < self.state.seq - 1000:  # (a restart)
                self.state, self.state_at = msg, time.monotonic()
                self.cond.notify_all()

    def _on_status(self, sample: zenoh.Sample) -> None:
        msg = decode_robot_or_drop(sample.payload.to_bytes(), DriverStatus, self.drops)
        if msg is None or msg.robot_id != self.robot_id:
            return
        with self.cond:
            self.status = msg
            self.cond.notify_all()

    def next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def command(self, positions: np.ndarray, deadline_s: float) -> int:
        seq = self.next_seq()
        now = time.time()
        self._command.put(encode_robot(JointCommand(robot_id=self.robot_id, seq=seq, time=now,
                                                    deadline=now + deadline_s,
                                                    positions=tuple(float(x) for x in positions))))
        return seq

    def reset(self, positions: np.ndarray, label: str, prompt: str) -> int:
        seq = self.next_seq()
        self._reset.put(encode_robot(ResetRequest(robot_id=self.robot_id, seq=seq, time=time.time(),
                                                  positions=tuple(float(x) for x in positions), label=label,
                                                  operator_prompt=prompt)))
        return seq

    def wait(self, ready: Callable[[], bool], timeout_s: float) -> bool:
        """Wait (up to ``timeout_s``) until ``ready()`` (called with the lock held) is true."""
        with self.cond:
            return self.cond.wait_for(ready, timeout_s)


READY_RETRY_S = 2.0
"""A driver still ``ready`` from the reset before this long after a reset request was put has not seen it
(lost while the router was down): it is put again. Long, so that a slow status is not taken for a loss
(a second request would make the driver reset again)."""


class HardwareEnv(gym.Env):
    """The task on the robot (see the module docstring). One per robot; :meth:`close` it."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(self, link: RobotLink, robot: RobotConfig, env_kwargs: dict[str, Any], stop: threading.Event,
                 say: Callable[[str], None]) -> None:
        self.link, self.cfg, self.stop, self.say = link, robot, stop, say
        self.task = task = parse(DisentangleConfig, dict(env_kwargs), source="env.kwargs")
        self.horizon = int(task.horizon)
        self._scale = float(task.max_joint_step)
        self._success_distance = float(task.success_distance)
        self._starts = load_starts(task.starts_file)
        self.kin = ArmKinematics()
        self.safety = SafetyLayer(robot, self.kin, say)
        self.observation_space = spaces.Box(low=self.kin.lower.astype(np.float32),
                                            high=self.kin.upper.astype(np.float32), dtype=np.float32)
        self.action_space = spaces.Box(low=-1.0, high=1.0, shape=(N_JOINTS,), dtype=np.float32)
        self.stops: Counter[str] = Counter()
        self.stop_reason = ""
        self._t = 0
        self._target = np.zeros(N_JOINTS)
        self._measured = np.zeros(N_JOINTS)
        self._state_seq = -1

    # --- starts ---------------------------------------------------------------------------------------
    def eval_starts(self) -> list[np.ndarray]:
        return [np.array(q) for q in self._starts.test]

    def train_starts(self) -> list[np.ndarray]:
        return [np.array(q) for q in self._starts.train]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        start = start_from_options(options)
        if isinstance(start, str) and start in (TRAIN, EVAL):
            group = self._starts.train if start == TRAIN else self._starts.test
            k = int(self.np_random.integers(len(group)))
            q, label = np.array(group[k]), f"{'train' if start == TRAIN else 'test'}/{k}"
        else:
            q = np.asarray(start, dtype=np.float64).reshape(N_JOINTS)
            named = [f"train/{i}" for i, s in enumerate(self._starts.train) if np.array_equal(q, s)]
            label = named[0] if named else "explicit"
        prompt = f"entangle the S at start {label}, then confirm"
        deadline = time.monotonic() + self.cfg.reset_timeout_s
        seq = self.link.reset(q, label, prompt)
        sent = time.monotonic()
        while True:
            if self.stop.is_set() or time.monotonic() > deadline:
                raise HardwareUnavailableError(f"robot {self.link.robot_id} not ready for {label} "
                                               f"({'stopping' if self.stop.is_set() else 'reset timed out'})")
            ok = self.link.wait(functools.partial(self._ready_for, seq), 0.2)
            if ok:
                break
            st = self.link.status
            waited = time.monotonic() - sent
            if st is not None and st.reset_seq != seq and (
                    (st.state == "idle" and waited > 0.25) or (st.state == "ready" and waited > READY_RETRY_S)):
                # refused (e-stop, since released) or lost (put while the router was down: the driver is
                # idle, or still ready from the reset before): again
                seq = self.link.reset(q, label, prompt)
                sent = time.monotonic()
        # a joint state measured after the driver got ready
        since = self.link.state.seq if self.link.state is not None else -1
        if not self.link.wait(lambda: self.link.state is not None and self.link.state.seq > since,
                              self.cfg.stale_state_s * 5):
            raise HardwareUnavailableError(f"robot {self.link.robot_id}: no joint state after the reset")
        js = self.link.state
        assert js is not None
        self._measured = np.array(js.positions)
        self._state_seq = js.seq
        self._target = self.safety.start_target(self._measured)
        self._t = 0
        self.stop_reason = ""
        return self._measured.astype(np.float32), {"start": label, "reset_seq": seq}

    def _ready_for(self, seq: int) -> bool:
        st = self.link.status
        return st is not None and st.reset_seq == seq and st.state == "ready"

    # --- one control period ------------------------------------------------------------------------------
    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        t = self._t
        self._t = t + 1
        proposed = self._target + a * self._scale if a.shape == (N_JOINTS,) else np.full(N_JOINTS, np.nan)
        f = self.safety.filter(proposed, self._target, self._measured)
        info: dict[str, Any] = {"t": t, "safety": f.events, "success": False, "collision": False}
        obs = self._measured.astype(np.float32)
        if f.stop:
            self.link.command(self._target, 2 * self.cfg.period_s)  # hold where it is
            return obs, 0.0, False, True, self._stopped(info, "non_finite_action")
        self._target = f.target
        seq = self.link.command(f.target, 2 * self.cfg.period_s)
        answered = self.link.wait(lambda: self.link.state is not None and (
            self.link.state.command_seq >= seq or self.link.state.state not in ("ready", "moving")),
            self.cfg.stale_state_s)
        js = self.link.state
        if not answered or js is None:
            return obs, 0.0, False, True, self._stopped(info, "stale_state")
        self._measured = np.array(js.positions)
        self._state_seq = js.seq
        obs = self._measured.astype(np.float32)
        info["distance"] = distance = self.kin.distance(self._measured)
        if js.state == "protective_stop":
            info["collision"] = True
            return obs, self.task.collision_penalty(t), True, False, self._stopped(info, "protective_stop")
        if js.state == "estop":
            return obs, 0.0, False, True, self._stopped(info, "estop")
        if js.state not in ("ready", "moving"):
            return obs, 0.0, False, True, self._stopped(info, "driver_state")
        a_clipped = np.clip(a, -1.0, 1.0)
        if distance >= self._success_distance:
            info["success"] = True
            return obs, 1.0, True, False, info
        return obs, self.task.action_penalty(float(np.linalg.norm(a_clipped))), False, self._t >= self.horizon, info

    def _stopped(self, info: dict[str, Any], reason: str) -> dict[str, Any]:
        self.stops[reason] += 1
        self.stop_reason = reason
        info["stop_reason"] = reason
        self.say(f"episode stopped at step {info['t']}: {reason}")
        return info

    def close(self) -> None:
        self.kin.close()
        super().close()
