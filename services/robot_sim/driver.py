"""The simulated robot: the KUKA iiwa of ``arl/Disentangle-v0`` behind the driver protocol, in real time.

It behaves as a real driver does (docs/robot.md), so that everything above it is tested against the
protocol, not against a simulator: a control loop on the wall clock at ``control_hz`` (a tick every
period whether or not anyone commands; no stepping on demand), commands that take effect
``command_latency_s`` after they arrive, joint states with Gaussian noise, joint motion limited to
``max_velocity``, a protective stop when the arm (gripper and S included) would collide with the O, the
table or itself, a watchdog that holds position when no valid command came within one control period
plus ``watchdog_margin_s``, a latched e-stop, and resets that move at ``reset_speed`` to a start and
then wait for the operator's confirmation (the S is entangled by hand), unless ``auto_confirm_s``
stands in for the operator.

The motion during a reset is not collision-checked: on the real robot the operator sets the S up by
hand at the start; here the start's configuration is simply reached.

:class:`SimRobot` is the state machine (one :meth:`SimRobot.tick` per control period, called by the
loop in :func:`run`); the Zenoh callbacks only decode and queue.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from common.envs.disentangle import N_JOINTS, Disentangle
from common.keys import RunKeys
from common.messages import DropCounter, Status, encode
from common.robot_protocol import (
    ACCEPTS_COMMANDS,
    DriverStatus,
    EStop,
    JointCommand,
    JointState,
    ResetConfirm,
    ResetRequest,
    decode_robot_or_drop,
    encode_robot,
)
from common.service_config import RobotConfig, run_shape
from common.zenoh_session import open_session
from services.runtime import ServiceArgs, env_dims, log, stop_event

SERVICE = "robot"
PRINCIPAL = "robot"
CHECK_STEP_RAD = 0.004
"""Most a joint moves between two collision checks within one control period."""
STATUS_EVERY_S = 1.0


@dataclass
class Inbox:
    """What the subscribers received, for the control loop's next tick (callbacks only append)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    commands: list[tuple[float, JointCommand]] = field(default_factory=list)
    """(monotonic time it takes effect, command)."""
    resets: list[ResetRequest] = field(default_factory=list)
    confirms: list[ResetConfirm] = field(default_factory=list)
    estops: list[tuple[EStop, bool]] = field(default_factory=list)
    """(message, came on the release key)."""

    def take(self) -> tuple[list[tuple[float, JointCommand]], list[ResetRequest], list[ResetConfirm],
                            list[tuple[EStop, bool]]]:
        with self.lock:
            out = self.commands, self.resets, self.confirms, self.estops
            self.commands, self.resets, self.confirms, self.estops = [], [], [], []
        return out


class SimRobot:
    """The driver's state machine and the simulated arm (see the module docstring)."""

    def __init__(self, cfg: RobotConfig, robot_id: str, env: Disentangle, say: Callable[[str], None],
                 seed: int = 0) -> None:
        self.cfg, self.robot_id, self.env, self.say = cfg, robot_id, env, say
        self.period = cfg.period_s
        self.rng = np.random.default_rng(seed)
        self.lower, self.upper = env.lower.copy(), env.upper.copy()
        self.q = np.array(env.train_starts()[0], dtype=np.float64)  # where it stands when switched on
        self.target = self.q.copy()
        self.state, self.reason, self.prompt = "idle", "started: waiting for a reset", ""
        self.reset_seq = -1
        self.reset_target: np.ndarray | None = None
        self.reached_at: float | None = None
        self.last_command_seq = -1
        self.last_command_at: float | None = None  # monotonic time of the last valid command applied
        self.last_command_wall = 0.0
        self.seq = 0
        self.drops = DropCounter()
        self.counters: Counter[str] = Counter()
        self.changed = True
        self.stopping_since: float | None = None  # a hold (watchdog, e-stop) not yet at rest

    # --- one control period ------------------------------------------------------------------------
    def tick(self, now: float, wall: float, inbox: Inbox) -> JointState:
        commands, resets, confirms, estops = inbox.take()
        for msg, release in estops:
            self._estop(msg, release, wall)
        for req in resets:
            self._reset(req)
        for conf in confirms:
            self._confirm(conf)
        if self.state in ("awaiting_operator", "protective_stop") and self.cfg.auto_confirm_s is not None \
                and self.reached_at is not None and now - self.reached_at >= self.cfg.auto_confirm_s:
            self._confirm(ResetConfirm(robot_id=self.robot_id, reset_seq=self.reset_seq, time=wall,
                                       operator="the stand-in operator (auto_confirm_s)"))
        due = [c for at, c in commands if at <= now]
        with inbox.lock:  # commands still in their latency go back, in order
            inbox.commands[:0] = [(at, c) for at, c in commands if at > now]
        for cmd in due:
            self._command(cmd, now, wall)
        if self.state == "moving" and self.last_command_at is not None \
                and now - self.last_command_at > self.period + self.cfg.watchdog_margin_s:
            self.target = self.q.copy()
            self.counters["watchdog_holds"] += 1
            gap = (now - self.last_command_at) * 1000
            self.say(f"watchdog: hold at {wall:.4f}: no valid command for {gap:.1f} ms (last seq "
                     f"{self.last_command_seq} applied at {self.last_command_wall:.4f}); limit "
                     f"{(self.period + self.cfg.watchdog_margin_s) * 1000:.1f} ms")
            self._set("ready", "watchdog: no valid command within a control period")
            self.stopping_since = wall
        previous = self.q.copy()
        self._move(now)
        velocities = (self.q - previous) / self.period
        if self.stopping_since is not None and not np.any(velocities):
            self.say(f"at rest at {wall:.4f}, {(wall - self.stopping_since) * 1000:.1f} ms after the hold")
            self.stopping_since = None
        self.counters["periods"] += 1
        self.seq += 1
        noise = self.rng.normal(0.0, self.cfg.state_noise_rad, N_JOINTS) if self.cfg.state_noise_rad else 0.0
        return JointState(robot_id=self.robot_id, seq=self.seq, time=wall,
                          positions=tuple((self.q + noise).tolist()), velocities=tuple(velocities.tolist()),
                          command_seq=self.last_command_seq, state=self.state)

    def _move(self, now: float) -> None:
        if self.state == "resetting" and self.reset_target is not None:
            step = self.cfg.reset_speed * self.period
            delta = np.clip(self.reset_target - self.q, -step, step)
            self.q = self.q + delta
            if np.all(np.abs(self.reset_target - self.q) < 1e-9):
                self.q = self.reset_target.copy()
                self.target = self.q.copy()
                self.reached_at = now
                if self.prompt:
                    self._set("awaiting_operator", f"at start of reset {self.reset_seq}: waiting for the operator")
                else:
                    self._ready(f"reset {self.reset_seq} done")
            return
        if self.state not in ACCEPTS_COMMANDS:
            return
        step = self.cfg.max_velocity * self.period
        delta = np.clip(self.target - self.q, -step, step)
        if not np.any(delta):
            return
        n = max(1, math.ceil(float(np.max(np.abs(delta))) / CHECK_STEP_RAD))
        for k in range(1, n + 1):
            qk = self.q + delta * (k / n)
            if self.env.in_collision(qk):
                self.q = self.q + delta * ((k - 1) / n)
                self.target = self.q.copy()
                self.counters["protective_stops"] += 1
                self.say(f"protective stop: collision at {time.time():.4f} (check {k}/{n} of the period)")
                self._set("protective_stop", "collision")
                self.prompt = "protective stop (collision): clear it, then confirm"
                self.reached_at = now  # (the stand-in operator's clock)
                return
        self.q = self.q + delta

    # --- messages ----------------------------------------------------------------------------------
    def _command(self, cmd: JointCommand, now: float, wall: float) -> None:
        reason = None
        if cmd.robot_id != self.robot_id:
            reason = "wrong_robot"
        elif cmd.seq <= self.last_command_seq:
            reason = "out_of_order"
        elif wall > cmd.deadline:
            reason = "late"
        elif self.state not in ACCEPTS_COMMANDS:
            reason = "refused_state"
        elif len(cmd.positions) != N_JOINTS:
            reason = "bad_shape"
        else:
            target = np.array(cmd.positions)
            if np.any(target < self.lower) or np.any(target > self.upper):
                reason = "outside_limits"
            elif np.max(np.abs(target - self.q)) > 2.0 * self.cfg.max_velocity * self.period:
                reason = "too_far"
        if reason is not None:
            self.drops.add(reason)
            return
        self.target = np.array(cmd.positions)
        self.last_command_seq, self.last_command_at, self.last_command_wall = cmd.seq, now, wall
        self.counters["commands_applied"] += 1
        self.stopping_since = None
        if self.state != "moving":
            self._set("moving", "following commands")

    def _reset(self, req: ResetRequest) -> None:
        if req.robot_id != self.robot_id:
            self.drops.add("wrong_robot")
        elif self.state in ("estop", "protective_stop"):  # released / cleared by the operator first
            self.drops.add("refused_state")
        elif req.seq <= self.reset_seq:
            self.drops.add("out_of_order")
        elif len(req.positions) != N_JOINTS:
            self.drops.add("bad_shape")
        elif np.any(np.array(req.positions) < self.lower) or np.any(np.array(req.positions) > self.upper):
            self.drops.add("outside_limits")
        else:
            self.reset_seq, self.reset_target = req.seq, np.array(req.positions)
            self.prompt = req.operator_prompt
            self.reached_at = None
            self.target = self.q.copy()
            self.counters["resets"] += 1
            self._set("resetting", f"reset {req.seq} to {req.label} at {self.cfg.reset_speed} rad/s")

    def _confirm(self, conf: ResetConfirm) -> None:
        if conf.robot_id != self.robot_id:
            self.drops.add("wrong_robot")
        elif self.state not in ("awaiting_operator", "protective_stop") or conf.reset_seq != self.reset_seq:
            self.drops.add("unconfirmed")
        elif self.state == "protective_stop":
            self.prompt = ""
            self.say(f"protective stop cleared by {conf.operator}")
            self._set("idle", f"protective stop cleared by {conf.operator}: a reset is needed")
        else:
            self._ready(f"reset {self.reset_seq} confirmed by {conf.operator}")

    def _estop(self, msg: EStop, release: bool, wall: float) -> None:
        if release:
            if not msg.engaged and self.state == "estop":
                self.say(f"e-stop released by {msg.source} at {wall:.4f}: {msg.reason}")
                self._set("idle", f"e-stop released by {msg.source}: a reset is needed")
            elif msg.engaged:
                self.drops.add("bad_value")
            return
        if not msg.engaged:
            self.drops.add("bad_value")  # a release on the engage key: only the operator's key releases
            return
        self.counters["estops"] += 1
        if self.state != "estop":
            self.target = self.q.copy()
            self.stopping_since = wall
            self.say(f"e-stop engaged at {wall:.4f} by {msg.source} (sent {msg.time:.4f}, "
                     f"{(wall - msg.time) * 1000:.1f} ms before): {msg.reason}")
            self._set("estop", f"estop: {msg.source}: {msg.reason}"[:200])

    def _ready(self, why: str) -> None:
        self.prompt = ""
        self.target = self.q.copy()
        self.last_command_at = None
        self._set("ready", why)

    def _set(self, state: str, reason: str) -> None:
        if state != self.state or reason != self.reason:
            self.changed = True
        if state != self.state:
            self.counters[f"entered_{state}"] += 1
        self.state, self.reason = state, reason

    def status(self, wall: float, timing: dict[str, float]) -> DriverStatus:
        self.changed = False
        counters: dict[str, int | float] = {**self.counters, **timing,
                                            **{f"dropped_{k}": v for k, v in self.drops.snapshot().items()}}
        return DriverStatus(robot_id=self.robot_id, seq=self.seq, time=wall, state=self.state, reason=self.reason,
                            operator_prompt=self.prompt, reset_seq=self.reset_seq, counters=counters)


class Timing:
    """The control loop's own timing: intervals between ticks and lateness against the schedule."""

    def __init__(self, n: int = 5000) -> None:
        self.intervals: deque[float] = deque(maxlen=n)
        self.lateness: deque[float] = deque(maxlen=n)
        self.overruns = 0

    def summary(self) -> dict[str, float]:
        if not self.intervals:
            return {"overruns": self.overruns}
        iv = np.array(self.intervals) * 1000
        late = np.array(self.lateness) * 1000
        return {"period_p50_ms": float(np.percentile(iv, 50)), "period_p99_ms": float(np.percentile(iv, 99)),
                "late_p50_ms": float(np.percentile(late, 50)), "late_p99_ms": float(np.percentile(late, 99)),
                "overruns": self.overruns, "timed_periods": len(iv)}


def run(args: ServiceArgs) -> int:
    """The simulated robot's process: the control loop in the main thread until SIGINT/SIGTERM."""
    cfg, svc = args.config, args.config.service
    rc = svc.robot
    robot_id = args.process_id
    say = log(SERVICE, robot_id)
    stop = stop_event()
    keys = RunKeys(svc.run_id)
    obs_dim, act_dim, _ = env_dims(cfg)
    shape = run_shape(cfg, obs_dim, act_dim)
    env = Disentangle(**{k: v for k, v in cfg.env.kwargs.items() if k in ("starts_file",)})
    robot = SimRobot(rc, robot_id, env, say, seed=cfg.seed)
    inbox = Inbox()
    timing = Timing()
    started = time.time()
    if (insecure := svc.security_line()) is not None:
        say(insecure)
    try:
        with open_session(svc.zenoh_client(args.connect, PRINCIPAL)) as session:
            def on_command(sample: zenoh.Sample) -> None:
                msg = decode_robot_or_drop(sample.payload.to_bytes(), JointCommand, robot.drops)
                if msg is not None:
                    with inbox.lock:
                        inbox.commands.append((time.monotonic() + rc.command_latency_s, msg))

            def on_reset(sample: zenoh.Sample) -> None:
                msg = decode_robot_or_drop(sample.payload.to_bytes(), ResetRequest, robot.drops)
                if msg is not None:
                    with inbox.lock:
                        inbox.resets.append(msg)

            def on_confirm(sample: zenoh.Sample) -> None:
                msg = decode_robot_or_drop(sample.payload.to_bytes(), ResetConfirm, robot.drops)
                if msg is not None:
                    with inbox.lock:
                        inbox.confirms.append(msg)

            def on_estop(release: bool) -> Callable[[zenoh.Sample], None]:
                def handle(sample: zenoh.Sample) -> None:
                    msg = decode_robot_or_drop(sample.payload.to_bytes(), EStop, robot.drops)
                    if msg is not None:
                        with inbox.lock:
                            inbox.estops.append((msg, release))
                return handle

            def on_status_query(query: zenoh.Query) -> None:
                st = Status(run_id=svc.run_id, service=SERVICE, process_id=robot_id, time=time.time(),
                            counters={**robot.counters, **timing.summary(), "uptime_s": time.time() - started},
                            dropped=robot.drops.snapshot(),
                            info={"pid": os.getpid(), "state": robot.state, "reason": robot.reason,
                                  "operator_prompt": robot.prompt})
                query.reply(keys.status(SERVICE, robot_id), encode(st, shape.limits))

            session.declare_subscriber(keys.robot(robot_id, "command"), on_command)
            session.declare_subscriber(keys.robot(robot_id, "reset"), on_reset)
            session.declare_subscriber(keys.robot(robot_id, "confirm"), on_confirm)
            session.declare_subscriber(keys.estop_engage, on_estop(False))
            session.declare_subscriber(keys.estop_release, on_estop(True))
            session.declare_queryable(keys.status(SERVICE, robot_id), on_status_query)
            state_pub = session.declare_publisher(keys.robot(robot_id, "state"),
                                                  congestion_control=zenoh.CongestionControl.DROP,
                                                  priority=zenoh.Priority.REAL_TIME, express=True)
            status_pub = session.declare_publisher(keys.robot(robot_id, "driver_status"),
                                                   congestion_control=zenoh.CongestionControl.DROP)
            token = session.liveliness().declare_token(keys.alive(SERVICE, robot_id))
            say(f"ready: {rc.control_hz:g} Hz, latency {rc.command_latency_s * 1000:g} ms, noise "
                f"{rc.state_noise_rad:g} rad, watchdog {(rc.period_s + rc.watchdog_margin_s) * 1000:.0f} ms, "
                f"auto-confirm {rc.auto_confirm_s}")
            period = rc.period_s
            t0 = time.monotonic()
            k = 0
            last_tick: float | None = None
            last_status = 0.0
            while not stop.is_set():
                k += 1
                due = t0 + k * period
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                now = time.monotonic()
                if now - due > period:  # a whole period missed: re-anchor the schedule (counted)
                    timing.overruns += 1
                    t0, k = now, 0
                wall = time.time()
                if last_tick is not None:
                    timing.intervals.append(now - last_tick)
                    timing.lateness.append(max(0.0, now - due))
                last_tick = now
                js = robot.tick(now, wall, inbox)
                state_pub.put(encode_robot(js))
                if robot.changed or now - last_status >= STATUS_EVERY_S:
                    last_status = now
                    status_pub.put(encode_robot(robot.status(wall, timing.summary())))
            say(f"stopping: {dict(robot.counters)}, timing {timing.summary()}, dropped {robot.drops.snapshot()}")
            time.sleep(min(svc.linger_s, 0.5))
            token.undeclare()
    finally:
        env.close()
    return 0
