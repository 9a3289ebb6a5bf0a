"""The distributed service's config: the run config of ``arl train`` plus a ``service`` section.

``arl run CONFIG`` and every service (``python -m services.<name> --config CONFIG``) read the same file,
parsed with :func:`common.config.parse` (unknown keys rejected, every error listed at once). A file
without a ``service`` section gets the defaults below, so every config of ``arl train`` also runs as a
service; ``arl train`` itself rejects a ``service`` section (it is not part of :class:`RunConfig`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from common.arl.run_config import RunConfig, load_run_config
from common.config import path_is
from common.keys import is_valid_id
from common.messages import DEFAULT_LIMITS, Limits, RunShape
from common.zenoh_session import ZENOH_HEADROOM, ZenohConfig

DONE_WAIT_MAX_S = 50.0
"""Largest ``service.done_wait_s``: the coordinator waits this long and 10 s more for every process to leave
once the run is done (``services.coordinator.state.EXIT_TIMEOUT_S``)."""


@dataclass
class RobotConfig:
    """A robot in the run (docs/robot.md): its driver, its hardware actors, and the safety layer's limits.

    robot_id:
        The robot's id (its keys are ``arl/<run>/robot/<robot_id>/...``); ``--robot`` overrides it.
    simulate:
        ``arl run`` starts the simulated robot (``python -m services.robot_sim``) when there are hardware
        actors; false: a real driver is started by hand.
    hardware_actors:
        Hardware actors ``arl run`` starts (0 or 1: one robot, one actor).
    phases:
        The training phases in which hardware actors take episodes (tickets); the adversary never acts
        on hardware (episodes start from the reset distribution), and the sim evaluation rounds are the
        simulated actors' alone.
    control_hz:
        The driver's control rate, and the hardware actor's step rate.
    command_latency_s / state_noise_rad:
        The simulated robot's command latency and joint-state noise (standard deviation).
    watchdog_margin_s:
        The driver holds position when no valid command came within one control period plus this.
    stale_state_s:
        The hardware actor ends the episode (flagged ``stale_state``) when no joint state came this long.
    joint_margin_rad:
        Targets are kept this far inside the URDF's joint limits.
    max_step_rad / max_velocity:
        Most a target may move from the previous one per step, and from the measured position per
        control period divided by the period (rad/s).
    workspace_low / workspace_high:
        The box (world frame, m) the flange and the S's centre must stay in (forward kinematics).
    reset_speed:
        Joint speed (rad/s) of the scripted reset motion.
    eval_episodes:
        At each evaluation round, a hardware actor runs this many deterministic protagonist episodes
        from the training starts in turn (the reset distribution: the paper's real-world evaluation),
        reported apart from the sim evaluation (``hardware_evaluations.json``, ``summary.json``).
    reset_timeout_s:
        Longest the hardware actor waits for a reset (and the operator) before giving the episode up.
    join_timeout_s:
        How long, from the coordinator's start, the run waits for the ``hardware_actors`` it declares before
        it gives the phases of ``phases`` to the simulated actors alone (0: no wait). Until they are there
        no ticket of those phases is issued: the simulated actors would otherwise run them all while the
        robot comes up (~3 s), and the robot would take no episode.
    auto_confirm_s:
        The simulated robot only: a stand-in operator confirms each reset this long after the arm got
        there (null: wait for a person: ``arl operator`` or a :class:`ResetConfirm`).
    """

    robot_id: str = "iiwa-sim-0"
    simulate: bool = True
    hardware_actors: int = 0
    phases: list[str] = field(default_factory=lambda: ["protagonist"])
    control_hz: float = 50.0
    command_latency_s: float = 0.002
    state_noise_rad: float = 1e-4
    watchdog_margin_s: float = 0.01
    stale_state_s: float = 0.1
    joint_margin_rad: float = 0.05
    max_step_rad: float = 0.02
    max_velocity: float = 1.5
    workspace_low: list[float] = field(default_factory=lambda: [-0.2, -0.7, 0.05])
    workspace_high: list[float] = field(default_factory=lambda: [1.0, 0.7, 1.3])
    reset_speed: float = 0.8
    reset_timeout_s: float = 120.0
    join_timeout_s: float = 60.0
    eval_episodes: int = 0
    auto_confirm_s: float | None = None

    @property
    def period_s(self) -> float:
        return 1.0 / self.control_hz

    def validate(self) -> list[str]:
        errors = []
        if not is_valid_id(self.robot_id):
            errors.append(f"robot_id: {self.robot_id!r} is not an id (1-64 characters of [A-Za-z0-9._-])")
        if self.hardware_actors not in (0, 1):
            errors.append(f"hardware_actors: 0 or 1 (one robot drives one actor), got {self.hardware_actors}")
        for ph in self.phases:
            if ph not in ("adversary", "protagonist"):
                errors.append(f"phases: {ph!r} is not a training phase (adversary, protagonist)")
        if not 1.0 <= self.control_hz <= 1000.0:
            errors.append(f"control_hz: must be in [1, 1000], got {self.control_hz}")
        for name in ("command_latency_s", "state_noise_rad", "watchdog_margin_s", "joint_margin_rad"):
            if not 0.0 <= getattr(self, name) < 1.0:
                errors.append(f"{name}: must be in [0, 1), got {getattr(self, name)}")
        for name in ("stale_state_s", "max_step_rad", "max_velocity", "reset_speed", "reset_timeout_s"):
            if not getattr(self, name) > 0.0:
                errors.append(f"{name}: must be positive, got {getattr(self, name)}")
        if len(self.workspace_low) != 3 or len(self.workspace_high) != 3:
            errors.append("workspace_low/workspace_high: 3 numbers each (x, y, z in m)")
        elif any(lo >= hi for lo, hi in zip(self.workspace_low, self.workspace_high, strict=True)):
            errors.append("workspace_low: must be below workspace_high on every axis")
        if not 0.0 <= self.join_timeout_s <= 3600.0:
            errors.append(f"join_timeout_s: must be in [0, 3600], got {self.join_timeout_s}")
        if self.eval_episodes < 0:
            errors.append(f"eval_episodes: must be 0 or more, got {self.eval_episodes}")
        if self.auto_confirm_s is not None and self.auto_confirm_s < 0:
            errors.append(f"auto_confirm_s: must be null or at least 0, got {self.auto_confirm_s}")
        return errors


@dataclass
class ServiceConfig:
    """How the run is deployed as processes talking over Zenoh.

    run_id:
        The key prefix ``arl/<run_id>/``: two runs with different ids never see each other's messages.
    router_port:
        Port of the Zenoh router ``arl run`` starts on 127.0.0.1 (0: any free port).
    zenoh:
        How each service joins (``arl run`` replaces ``connect`` by its own router's endpoint; a service
        started alone takes ``--connect``).
    actors:
        Actor processes ``arl run`` starts.
    envs_per_actor:
        Environments each actor steps, one thread each (they share the process's weights and credits).
    max_lag_steps:
        Flow control: actors may be at most this many training steps ahead of what the learners have
        ingested and trained on (the learner's backlog, plus transitions still in flight). 0 = free-running
        (no credits: results may then depend on the number of actors).
    max_staleness_versions:
        A learner drops (and counts as ``stale``) a batch acted by a policy more than this many versions
        older than its own; 0 = keep everything. Staleness is reported in every learner's status.
    weights_every_updates:
        A learner publishes its policy (and the protagonist ``V_P``) every this many updates, and once more
        when its phase's work is done (the hand-over).
    checkpoint_every_updates:
        A learner writes its checkpoint every this many updates (and at exit).
    checkpoint_replay:
        Whether learner checkpoints include the replay buffer (needed to resume training exactly, and for
        a restarted learner to lose nothing: without it no batch is ever durable).
    retain_batches:
        Transition batches each actor keeps per role after sending them, until its learner's newest
        checkpoint set holds them; a learner that restarts from that set gets them again, so it loses
        nothing it had ingested (services/actor/retain.py). 0: keep none. A batch pushed out before it was
        durable is counted in the actor's status (``retain_overflow``): make it larger than the batches
        sent between two checkpoints (``checkpoint_every_updates``).
    resend_after_s:
        An actor sends a retained batch again when its learner's status shows it has not received it
        this long after it was (last) sent: a batch lost in transit (a router outage, a partition) with no
        learner restart (docs/protocol.md section 9). Make it well above ``status_every_s`` and the
        learner's usual ingest delay (a batch still on its way is then a counted ``duplicate``, harmless).
        0: only after a learner restart.
    max_restarts:
        How many times ``arl run`` starts again a service process that died (non-zero exit or a signal)
        before the run finished, per process; 0: never (the run goes on without it, or stops).
    batch_transitions:
        Most transitions in one batch message (an actor also sends at the end of each episode, at every
        phase change and before it waits for credits).
    status_every_s:
        How often each process publishes its status (the coordinator's credits follow the learners').
    linger_s:
        How long a process keeps its session open after its last put (a closing session drops what is queued).
    done_wait_s:
        Longest an actor stays once the run is done, for its learners to confirm they hold every batch it
        sent (their final checkpoint set, or their ``received`` watermark), sending again what they show
        missing or what a learner restarted in the run's last seconds lost; it leaves as soon as they do.
        0: leave at once.
    max_message_bytes:
        Largest message any receiver accepts (the codec's limit; Zenoh's is set a little above it).
    credentials:
        A folder made by ``arl credentials`` (``arl run`` makes one per run in ``RUN_DIR/credentials``):
        each process authenticates to the router as its role, and the router enforces the access-control
        list of :mod:`common.credentials`. Required unless ``insecure``.
    robot:
        A robot and its hardware actors (:class:`RobotConfig`, docs/robot.md).
    insecure:
        ``true``: today's open mode, no authentication and no access control (anyone who reaches the
        router can join and publish anything); each process says so in one log line.
    ticket_lease_s:
        A ticket is a lease: an actor that holds tickets (or evaluation starts) and shows no progress (no
        episode report, no transition reaching a learner) for this long, counted while the learners are
        caught up, loses them to the others and gets no more tickets or credit until it shows progress.
    learner_stall_s:
        A learner that owes updates and has made none (or sent no status) for this long is named in the
        coordinator's status and ``arl run``'s progress line ("waiting for learner_protagonist: ...").
    """

    run_id: str = "run"
    router_port: int = 7447
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    actors: int = 2
    envs_per_actor: int = 1
    max_lag_steps: int = 2000
    max_staleness_versions: int = 0
    weights_every_updates: int = 50
    checkpoint_every_updates: int = 5000
    checkpoint_replay: bool = True
    retain_batches: int = 1024
    resend_after_s: float = 5.0
    max_restarts: int = 3
    batch_transitions: int = 256
    status_every_s: float = 0.1
    linger_s: float = 1.0
    done_wait_s: float = 30.0
    max_message_bytes: int = DEFAULT_LIMITS.max_message_bytes
    credentials: str | None = None
    insecure: bool = False
    ticket_lease_s: float = 30.0
    learner_stall_s: float = 30.0
    robot: RobotConfig = field(default_factory=RobotConfig)

    def validate(self) -> list[str]:
        errors = []
        if not is_valid_id(self.run_id):
            errors.append(f"run_id: {self.run_id!r} is not an id (1-64 characters of [A-Za-z0-9._-])")
        if not 0 <= self.router_port <= 65535:
            errors.append(f"router_port: must be in [0, 65535], got {self.router_port}")
        if self.actors < 0:
            errors.append(f"actors: must be 0 (all actors external) or more, got {self.actors}")
        for name in ("envs_per_actor", "weights_every_updates", "checkpoint_every_updates",
                     "batch_transitions"):
            if getattr(self, name) < 1:
                errors.append(f"{name}: must be at least 1, got {getattr(self, name)}")
        if self.batch_transitions > DEFAULT_LIMITS.max_batch:
            errors.append(f"batch_transitions: at most {DEFAULT_LIMITS.max_batch}")
        for name in ("retain_batches", "max_restarts"):
            if getattr(self, name) < 0:
                errors.append(f"{name}: must be 0 or more, got {getattr(self, name)}")
        if self.max_staleness_versions < 0:
            errors.append(f"max_staleness_versions: must be 0 (off) or more, got {self.max_staleness_versions}")
        if self.max_lag_steps < 0:
            errors.append(f"max_lag_steps: must be 0 (free-running) or more, got {self.max_lag_steps}")
        if not self.status_every_s > 0:
            errors.append(f"status_every_s: must be positive, got {self.status_every_s}")
        for name in ("ticket_lease_s", "learner_stall_s"):
            if not getattr(self, name) > 0:
                errors.append(f"{name}: must be positive (seconds), got {getattr(self, name)}")
        if self.resend_after_s != 0 and not self.resend_after_s > self.status_every_s:
            errors.append(f"resend_after_s: must be 0 (off) or above status_every_s ({self.status_every_s}), "
                          f"got {self.resend_after_s}")
        if self.linger_s < 0:
            errors.append(f"linger_s: must be 0 or more, got {self.linger_s}")
        if not 0 <= self.done_wait_s <= DONE_WAIT_MAX_S:
            errors.append(f"done_wait_s: must be in [0, {DONE_WAIT_MAX_S:g}] (the coordinator waits "
                          f"{DONE_WAIT_MAX_S:g} s for everyone to leave), got {self.done_wait_s}")
        if not 4096 <= self.max_message_bytes <= DEFAULT_LIMITS.max_message_bytes:
            errors.append(f"max_message_bytes: must be in [4096, {DEFAULT_LIMITS.max_message_bytes}]")
        if self.credentials is not None and not path_is("dir", self.credentials):
            errors.append(f"credentials: no such folder {self.credentials!r} (make one with `arl credentials DIR`)")
        errors += [f"zenoh.{p}" for p in self.zenoh.validate()]
        return errors

    @property
    def free_running(self) -> bool:
        return self.max_lag_steps == 0

    @property
    def limits(self) -> Limits:
        return Limits(max_message_bytes=self.max_message_bytes)

    def zenoh_client(self, connect: list[str] | None = None, principal: str | None = None) -> ZenohConfig:
        """The Zenoh config of a service process (``connect`` overrides the file's endpoints), which
        authenticates as ``principal`` (a service name, or ``observer``) unless the run is ``insecure``.
        :class:`common.credentials.CredentialsError` when credentials are needed and missing."""
        z = self.zenoh
        overrides = dict(z.overrides)
        if not self.insecure:
            from common.credentials import CredentialsError, client_overrides

            if principal is None:
                raise CredentialsError("internal: a secure run's Zenoh client needs its principal")
            if self.credentials is None:
                raise CredentialsError(
                    "service.credentials is not set: give a folder made by `arl credentials DIR` "
                    "(--set service.credentials=DIR), or --set service.insecure=true for the open mode")
            overrides.update(client_overrides(self.credentials, principal))
        return ZenohConfig(
            mode=z.mode, connect=list(connect) if connect is not None else list(z.connect), listen=z.listen,
            multicast_scouting=z.multicast_scouting, gossip_scouting=z.gossip_scouting,
            config_file=z.config_file, connect_timeout_ms=z.connect_timeout_ms, lease_ms=z.lease_ms,
            max_message_bytes=self.max_message_bytes + ZENOH_HEADROOM, shared_memory=z.shared_memory,
            overrides=overrides)

    def security_line(self) -> str | None:
        """The one log line of an insecure run (None when secure)."""
        if not self.insecure:
            return None
        return ("INSECURE: service.insecure is true: no authentication and no access control; any client "
                "that reaches the router can join the run and publish anything")


@dataclass
class ServiceRunConfig(RunConfig):
    """A :class:`RunConfig` (seed, env, arl, protagonist, adversary, eval) plus :class:`ServiceConfig`."""

    service: ServiceConfig = field(default_factory=ServiceConfig)


def load_service_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> ServiceRunConfig:
    """Read a run config for the service, apply ``KEY=VALUE`` overrides and validate everything."""
    return load_run_config(path, overrides, cls=ServiceRunConfig)


def run_shape(cfg: ServiceRunConfig, obs_dim: int, act_dim: int) -> RunShape:
    """What receivers of this run accept."""
    return RunShape(cfg.service.run_id, obs_dim, act_dim, cfg.service.limits)
