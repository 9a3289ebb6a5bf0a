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
        Whether learner checkpoints include the replay buffer (needed to resume training exactly).
    batch_transitions:
        Most transitions in one batch message (an actor also sends at the end of each episode, at every
        phase change and before it waits for credits).
    status_every_s:
        How often each process publishes its status (the coordinator's credits follow the learners').
    linger_s:
        How long a process keeps its session open after its last put (a closing session drops what is queued).
    max_message_bytes:
        Largest message any receiver accepts (the codec's limit; Zenoh's is set a little above it).
    credentials:
        A folder made by ``arl credentials`` (``arl run`` makes one per run in ``RUN_DIR/credentials``):
        each process authenticates to the router as its role, and the router enforces the access-control
        list of :mod:`common.credentials`. Required unless ``insecure``.
    insecure:
        ``true``: today's open mode, no authentication and no access control (anyone who reaches the
        router can join and publish anything); each process says so in one log line.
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
    batch_transitions: int = 256
    status_every_s: float = 0.1
    linger_s: float = 1.0
    max_message_bytes: int = DEFAULT_LIMITS.max_message_bytes
    credentials: str | None = None
    insecure: bool = False

    def validate(self) -> list[str]:
        errors = []
        if not is_valid_id(self.run_id):
            errors.append(f"run_id: {self.run_id!r} is not an id (1-64 characters of [A-Za-z0-9._-])")
        if not 0 <= self.router_port <= 65535:
            errors.append(f"router_port: must be in [0, 65535], got {self.router_port}")
        for name in ("actors", "envs_per_actor", "weights_every_updates", "checkpoint_every_updates",
                     "batch_transitions"):
            if getattr(self, name) < 1:
                errors.append(f"{name}: must be at least 1, got {getattr(self, name)}")
        if self.batch_transitions > DEFAULT_LIMITS.max_batch:
            errors.append(f"batch_transitions: at most {DEFAULT_LIMITS.max_batch}")
        if self.max_staleness_versions < 0:
            errors.append(f"max_staleness_versions: must be 0 (off) or more, got {self.max_staleness_versions}")
        if self.max_lag_steps < 0:
            errors.append(f"max_lag_steps: must be 0 (free-running) or more, got {self.max_lag_steps}")
        if not self.status_every_s > 0:
            errors.append(f"status_every_s: must be positive, got {self.status_every_s}")
        if self.linger_s < 0:
            errors.append(f"linger_s: must be 0 or more, got {self.linger_s}")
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
