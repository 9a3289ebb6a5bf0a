"""``docker compose -f deploy/compose.yaml up``, for real: images, a run to completion, actors from elsewhere.

Real Docker engine, real images, nothing mocked. The module first makes sure the base image exists
(``tests/docker/make_base_image.sh``: a local stand-in for ``python:3.11-slim``, since no registry can
be reached here), then builds the images with ``compose build`` (Docker's layer cache reuses what earlier
runs left: a few seconds; from nothing, ~7 minutes here, most of it downloading torch). Each test runs
its own compose project (unique name, its own network, volume and published router port), waits for it
with bounded timeouts, reads the results out of the project's named volume, and always removes the
project (``down -v``) and anything else it started, even when it fails.

Skipped, with the reason, only where no Docker engine (or no compose) is usable.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import tarfile
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from common.checkpoint_set import latest_set
from common.credentials import client_overrides
from common.keys import RunKeys
from common.service_config import load_service_config
from common.zenoh_session import ZenohConfig, endpoint, open_session
from services.launch import query_status
from tests.conftest import free_port
from tests.test_service import check_replay_exactly_once

ROOT = Path(__file__).resolve().parents[1]
COMPOSE_FILE = ROOT / "deploy" / "compose.yaml"
SMOKE = "configs/smoke.yaml"
BASE_SCRIPT = ROOT / "tests" / "docker" / "make_base_image.sh"
ACTOR_IMAGE = "arl-actor:latest"
LEARNER_IMAGE = "arl-learner:latest"
BUILD_TIMEOUT_S = 2400  # from nothing: the base image, ~4 GB of torch and its libraries
RUN_TIMEOUT_S = 300
SERVICES = ("router", "coordinator", "learner_protagonist", "learner_adversary", "actor")

pytestmark = [pytest.mark.docker, pytest.mark.timeout(BUILD_TIMEOUT_S + 2 * RUN_TIMEOUT_S)]


def _run(args: list[str], timeout: float, env: dict[str, str] | None = None,
         check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(args)} exited with {proc.returncode}:\n{proc.stdout[-4000:]}\n"
                             f"{proc.stderr[-4000:]}")
    return proc


def _compose_command() -> list[str] | None:
    """``docker compose`` (v2) where the plugin exists, else ``docker-compose`` (v1), else None."""
    if shutil.which("docker"):
        with_plugin = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
        if with_plugin.returncode == 0:
            return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


def _unusable() -> str | None:
    if not shutil.which("docker"):
        return "no 'docker' command: these tests need a Docker engine"
    try:
        info = subprocess.run(["docker", "info", "--format", "{{.ServerVersion}}"], capture_output=True,
                              text=True, timeout=30)
    except subprocess.TimeoutExpired:
        return "'docker info' did not answer within 30 s: no usable Docker engine"
    if info.returncode != 0:
        return f"no usable Docker engine ('docker info' failed: {info.stderr.strip()[:200]})"
    if _compose_command() is None:
        return "neither 'docker compose' (v2) nor 'docker-compose' (v1) is installed"
    return None


REASON = _unusable()
COMPOSE = _compose_command() or []
if REASON is not None:
    pytestmark.append(pytest.mark.skip(reason=REASON))


@pytest.fixture(scope="module")
def images() -> dict[str, float]:
    """The base stand-in and both images, built (or found in Docker's cache); seconds each step took."""
    took = {}
    t0 = time.monotonic()
    _run(["bash", str(BASE_SCRIPT)], timeout=900)
    took["base image"] = time.monotonic() - t0
    before = {name: _image_id(name) for name in (ACTOR_IMAGE, LEARNER_IMAGE)}
    t0 = time.monotonic()
    _run([*COMPOSE, "-f", str(COMPOSE_FILE), "build"], timeout=BUILD_TIMEOUT_S, env=_compose_env({}))
    took["compose build"] = time.monotonic() - t0
    for name, old in before.items():  # the image this build replaced (a source change): ours, drop it
        if old and old != _image_id(name):
            _run(["docker", "image", "rm", old], timeout=120, check=False)  # refused while still in use
    print(f"images: {', '.join(f'{k} {v:.0f} s' for k, v in took.items())}; sizes "
          f"{ {name: _image_size(name) for name in (ACTOR_IMAGE, LEARNER_IMAGE)} }")
    return took


def _image_id(image: str) -> str | None:
    found = _run(["docker", "image", "inspect", "--format", "{{.Id}}", image], timeout=30, check=False)
    return found.stdout.strip() if found.returncode == 0 else None


def _image_size(image: str) -> str:
    size = int(_run(["docker", "image", "inspect", "--format", "{{.Size}}", image], timeout=30).stdout)
    return f"{size / 1e6:.0f} MB"


def _compose_env(settings: dict[str, str]) -> dict[str, str]:
    """The environment for a compose command: ours only (nothing ARL_* or COMPOSE_* from the caller's)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ARL_", "COMPOSE_", "TORCH_INDEX"))}
    env.update(ARL_ACTOR_IMAGE=ACTOR_IMAGE, ARL_LEARNER_IMAGE=LEARNER_IMAGE, **settings)
    return env


def make_credentials_dir(folder: Path) -> Path:
    """The credentials of a compose run, made by the one command docs/deploy.md gives (files 0600, owned
    by the images' user, uid 10001)."""
    _run(["docker", "run", "--rm", "--network", "none", "--user", "0", "-v", f"{folder}:/out", ACTOR_IMAGE,
          "arl", "credentials", "/out", "--owner", "10001"], timeout=120)
    return folder


class Project:
    """One compose project of the test: its name, settings, and everything needed to clean it up."""

    def __init__(self, config: str, overrides: list[str], actors: int, credentials: Path) -> None:
        self.name = f"arltest{os.getpid()}{uuid.uuid4().hex[:6]}"
        self.port = free_port()
        self.config, self.overrides, self.actors = config, overrides, actors
        self.credentials = credentials
        self.env = _compose_env({"ARL_CONFIG": config, "ARL_ROUTER_PORT": str(self.port),
                                 "ARL_ARGS": " ".join(f"--set {o}" for o in overrides),
                                 "ARL_CREDENTIALS_DIR": str(credentials)})
        self.extra_containers: list[str] = []
        self.extra_networks: list[str] = []

    def compose(self, *args: str, timeout: float, check: bool = True) -> subprocess.CompletedProcess[str]:
        return _run([*COMPOSE, "-p", self.name, "-f", str(COMPOSE_FILE), *args], timeout=timeout,
                    env=self.env, check=check)

    def containers(self) -> list[dict[str, Any]]:
        """``docker inspect`` of every container of the project (by label: v1 and v2 name them differently)."""
        ids = _run(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={self.name}"],
                   timeout=30).stdout.split()
        if not ids:
            return []
        return json.loads(_run(["docker", "inspect", *ids], timeout=30).stdout)

    def wait_all_exited(self, timeout_s: float) -> list[dict[str, Any]]:
        deadline = time.monotonic() + timeout_s
        while True:
            found = self.containers()
            if found and all(c["State"]["Status"] == "exited" for c in found):
                return found
            if time.monotonic() > deadline:
                states = {c["Name"]: c["State"]["Status"] for c in found}
                raise AssertionError(f"not every container exited within {timeout_s:.0f} s: {states}\n"
                                     f"{self.logs()}")
            time.sleep(1.0)

    def volume(self) -> str:
        names = _run(["docker", "volume", "ls", "-q", "--filter", f"label=com.docker.compose.project={self.name}"],
                     timeout=30).stdout.split()
        assert len(names) == 1, names
        return names[0]

    def results(self, into: Path) -> Path:
        """Copy the run's volume into ``into``; the run dir inside it."""
        copy_volume(self.volume(), into)
        return into / self.resolved().service.run_id

    def resolved(self) -> Any:
        """The run's config as the services read it (less ``service.zenoh`` paths that exist only inside)."""
        return load_service_config(ROOT / self.config, [o for o in self.overrides
                                                        if not o.startswith("service.zenoh.")])

    def logs(self) -> str:
        out = self.compose("logs", "--no-color", "--tail", "40", timeout=60, check=False)
        return out.stdout[-8000:]

    def down(self) -> None:
        for name in self.extra_containers:
            _run(["docker", "rm", "-f", "-v", name], timeout=60, check=False)
        self.compose("down", "-v", "--remove-orphans", "-t", "10", timeout=180, check=False)
        for name in self.extra_networks:
            _run(["docker", "network", "rm", name], timeout=60, check=False)
        left = _run(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={self.name}"],
                    timeout=30).stdout.split()
        assert not left, f"containers left behind: {left}"


@pytest.fixture
def project(request: pytest.FixtureRequest, images: dict[str, float],
            tmp_path_factory: pytest.TempPathFactory) -> Iterator[Project]:
    config, overrides, actors = request.param
    p = Project(config, overrides, actors, make_credentials_dir(tmp_path_factory.mktemp("credentials")))
    try:
        yield p
    finally:
        p.down()


def copy_volume(volume: str, into: Path) -> None:
    """Everything in ``volume``, copied into ``into`` through a throwaway container (as docs/deploy.md does)."""
    data = subprocess.run(["docker", "run", "--rm", "--network", "none", "-v", f"{volume}:/app/runs:ro",
                           ACTOR_IMAGE, "tar", "-C", "/app/runs", "-cf", "-", "."],
                          capture_output=True, timeout=120, check=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(into, filter="data")


def expected_counts(cfg: Any) -> dict[str, int]:
    arl = cfg.arl
    out = {}
    for i in range(arl.iterations):
        if arl.adversary_episodes:
            out[f"{i}/adversary"] = arl.adversary_episodes
        out[f"{i}/protagonist"] = arl.protagonist_episodes
    return out


def metrics(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def check_results(project: Project, run_dir: Path, containers: list[dict[str, Any]]) -> dict[str, Any]:
    """Every container exited 0 without a restart, and :func:`check_run_dir`."""
    services = Counter(c["Config"]["Labels"]["com.docker.compose.service"] for c in containers)
    assert services == {**dict.fromkeys(SERVICES, 1), "actor": project.actors}, services
    exits = {c["Name"]: (c["State"]["ExitCode"], c["RestartCount"]) for c in containers}
    assert all(v == (0, 0) for v in exits.values()), f"(exit code, restarts): {exits}\n{project.logs()}"
    return check_run_dir(run_dir, expected_counts(project.resolved()))


def check_run_dir(run_dir: Path, expected: dict[str, int]) -> dict[str, Any]:
    """The run is complete, its counts exact per phase, its checkpoints and results there."""
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["done"] is True
    assert summary["counts"] == expected
    assert summary["episodes"]["duplicates"] == 0
    counted: Counter[str] = Counter()
    for m in metrics(run_dir):
        if m["kind"] == "episode" and m["counted"]:
            counted[f"{m['iteration']}/{m['phase']}"] += 1
    assert dict(counted) == expected  # exact, per phase: none lost, none counted twice
    for role in ("protagonist", "adversary"):
        found = latest_set(run_dir / "checkpoints" / role)
        assert found is not None, role
        for name in ("agent.npz", "replay.npz", "learner.json"):
            assert found.has(name), (role, name)
    for name in ("evaluations.json", "coordinator_state.json", "heatmap.png", "evaluation.md"):
        assert (run_dir / name).is_file(), name
    # The coordinator saved the resolved config beside the results (no arl run to do it here).
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["arl"]["iterations"] == len(expected) // 2
    return summary


@pytest.mark.parametrize("project", [(SMOKE, [], 3)], indirect=True)
def test_compose_up_runs_the_smoke_config_with_three_actors_to_completion(
        images: dict[str, float], project: Project, tmp_path: Path) -> None:
    t0 = time.monotonic()
    up = project.compose("up", "--no-build", "--scale", f"actor={project.actors}", timeout=RUN_TIMEOUT_S,
                         check=False)
    took = time.monotonic() - t0
    assert up.returncode == 0, up.stdout[-6000:] + up.stderr[-3000:]
    containers = project.containers()
    assert all(c["State"]["Status"] == "exited" for c in containers), "up returned with containers running"
    run_dir = project.results(tmp_path)
    check_results(project, run_dir, containers)
    actors = {m["actor_id"] for m in metrics(run_dir) if m["kind"] == "episode"}
    assert len(actors) == 3, actors  # three actors, each with its own id, all sent episodes
    print(f"compose up (3 actors, smoke config): {took:.1f} s")


def _external_actor(project: Project, actor_id: str) -> str:
    """Start an actor outside the compose project: its own container on its own network, joining through
    the router port published on the host (as an actor on another machine would)."""
    network = f"{project.name}-elsewhere"
    _run(["docker", "network", "create", network], timeout=60)
    project.extra_networks.append(network)
    name = f"{project.name}-{actor_id}"
    project.extra_containers.append(name)
    # It needs only the actor's password (never the router's dictionary): a folder with that one file.
    own = project.credentials.parent / f"{project.name}-actor-credentials"
    own.mkdir(mode=0o700)
    shutil.copy2(project.credentials / "actor.password", own / "actor.password")
    os.chown(own, 10001, -1)
    os.chown(own / "actor.password", 10001, -1)
    args = ["docker", "run", "-d", "--init", "--name", name, "--network", network,
            "--add-host", "host.docker.internal:host-gateway", "-v", f"{own}:/etc/arl/credentials:ro", ACTOR_IMAGE,
            "python", "-m", "services.actor", "--config", project.config,
            "--connect", endpoint("host.docker.internal", project.port), "--id", actor_id,
            "--set", "service.zenoh.connect_timeout_ms=10000", "--set", "service.credentials=/etc/arl/credentials"]
    for o in project.overrides:
        args += ["--set", o]
    _run(args, timeout=60)
    return name


JOIN_RUN = [
    "arl.iterations=20", "arl.adversary_episodes=10", "arl.protagonist_episodes=10",
    "protagonist.updates_per_step=2.0", "adversary.updates_per_step=2.0", "service.max_lag_steps=32",
]


@pytest.mark.parametrize("project", [(SMOKE, JOIN_RUN, 1)], indirect=True)
def test_an_actor_from_another_network_joins_a_compose_run_counts_and_leaves_mid_run(
        images: dict[str, float], project: Project, tmp_path: Path) -> None:
    t0 = time.monotonic()
    project.compose("up", "-d", "--no-build", "--scale", f"actor={project.actors}", timeout=120)
    keys = RunKeys(project.resolved().service.run_id)
    client = ZenohConfig(mode="client", connect=[endpoint("127.0.0.1", project.port)], connect_timeout_ms=5000,
                         overrides=client_overrides(project.credentials, "observer"))  # read-only, as `arl status`
    ext_id = "actor-elsewhere"
    deadline = time.monotonic() + RUN_TIMEOUT_S
    # The test asks the run where it stands through the published port, like `arl status` elsewhere.
    session = None
    while session is None:
        try:
            session = open_session(client)
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(1.0)
    with session:
        def coordinator() -> Any:
            found = query_status(session, keys, "coordinator", timeout_s=2.0)
            return found[0] if found else None

        while (st := coordinator()) is None or st.counters["episodes_counted"] < 5:
            assert time.monotonic() < deadline, f"the run never got going\n{project.logs()}"
            time.sleep(0.5)
        assert st.info["phase"] != "done"
        container = _external_actor(project, ext_id)
        joined_at = time.monotonic()
        while True:  # until the outside actor has had some episodes counted
            assert time.monotonic() < deadline, f"the outside actor never reported\n{project.logs()}"
            mine = [s for s in query_status(session, keys, "actor", timeout_s=2.0) if s.process_id == ext_id]
            if mine and mine[0].counters["episodes"] >= 3:
                break
            time.sleep(0.2)
        # The images' HEALTHCHECK command, in every container while the run is under way: each service
        # answers through Zenoh (the router: its port), the outside actor too.
        running = [c["Name"].lstrip("/") for c in project.containers() if c["State"]["Status"] == "running"]
        assert len(running) == len(SERVICES) - 1 + project.actors, running
        checks = {name: subprocess.Popen(["docker", "exec", name, "python", "-m", "services.healthcheck"],
                                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                  for name in [*running, container]}
        for name, check in checks.items():
            out, _ = check.communicate(timeout=60)
            assert check.returncode == 0 and out.startswith("healthy: "), (name, out)
        st = coordinator()
        assert st is not None and ext_id in st.info["members"]["actor"]
        assert st.info["phase"] != "done", "the run ended before the outside actor could leave mid-run"
        with_it = {"iteration": st.counters["iteration"], "phase": st.info["phase"]}
        _run(["docker", "kill", container], timeout=60)  # it leaves as a machine that drops off would
        killed_at, killed_wall = time.monotonic(), time.time()
        while True:
            st = coordinator()
            if st is not None and ext_id not in st.info["members"].get("actor", []):
                break
            assert time.monotonic() - killed_at < 10, "the coordinator did not notice the actor leaving"
            time.sleep(0.1)
        left_after = time.monotonic() - killed_at
    containers = project.wait_all_exited(max(10.0, deadline - time.monotonic()))
    took = time.monotonic() - t0
    run_dir = project.results(tmp_path)
    check_results(project, run_dir, containers)
    ms = metrics(run_dir)
    ext_counted = [m for m in ms if m["kind"] == "episode" and m["actor_id"] == ext_id and m["counted"]]
    assert ext_counted, "none of the outside actor's episodes counted"
    events = [(m["event"], m["process_id"]) for m in ms if m["kind"] == "membership"]
    assert ("join", ext_id) in events and ("leave", ext_id) in events
    after = [m for m in ms if m["kind"] == "episode" and m["counted"] and m["time"] > killed_wall]
    assert after, "no episode was counted after the outside actor left: the run did not go on without it"
    print(f"join/leave run: {took:.1f} s; the outside actor joined {killed_at - joined_at:.1f} s before it was "
          f"killed at {with_it}, {len(ext_counted)} of its episodes counted; its leaving seen in {left_after:.2f} s")


def _swarm_tasks(stack: str) -> dict[str, list[dict[str, Any]]]:
    """Service name -> the latest task of each of its slots (``docker inspect`` of the task)."""
    services = dict(line.split() for line in _run(
        ["docker", "service", "ls", "--filter", f"label=com.docker.stack.namespace={stack}", "--format",
         "{{.ID}} {{.Name}}"], timeout=30).stdout.splitlines())
    ids = _run(["docker", "stack", "ps", "-q", "--no-trunc", stack], timeout=30, check=False).stdout.split()
    # A task can be pruned between the two commands (swarm keeps a few per slot): inspect skips it.
    found = _run(["docker", "inspect", *ids], timeout=30, check=False).stdout if ids else ""
    tasks = json.loads(found) if found.strip() else []
    latest: dict[tuple[str, int], dict[str, Any]] = {}
    for t in tasks:
        key = (t["ServiceID"], t.get("Slot", 0))
        if key not in latest or t["CreatedAt"] > latest[key]["CreatedAt"]:
            latest[key] = t
    out: dict[str, list[dict[str, Any]]] = {}
    for (service_id, _), t in latest.items():
        names = [n for i, n in services.items() if service_id.startswith(i)]
        if names:  # (a task listed before its service: the next poll sees both)
            out.setdefault(names[0].removeprefix(f"{stack}_"), []).append(t)
    return out


def _stack_logs(stack: str) -> str:
    out = []
    for name in SERVICES:
        logs = _run(["docker", "service", "logs", "--no-trunc", "--tail", "15", f"{stack}_{name}"], timeout=60,
                    check=False)
        out.append(f"--- {name}\n{logs.stdout[-3000:]}{logs.stderr[-1000:]}")
    return "\n".join(out)


@pytest.mark.slow
def test_docker_stack_deploy_runs_the_same_compose_file_to_completion(images: dict[str, float],
                                                                      tmp_path: Path) -> None:
    info = _run(["docker", "info", "--format", "{{.Swarm.LocalNodeState}} {{.Swarm.ControlAvailable}}"],
                timeout=30).stdout.split()
    if info[0] == "active" and info[1] != "true":
        pytest.skip("this engine is a swarm worker: a stack is deployed from a manager")
    if info[0] not in ("active", "inactive"):
        pytest.skip(f"this engine's swarm state is {info[0]!r}")
    joined = info[0] == "inactive"
    stack = f"arlswarm{os.getpid()}{uuid.uuid4().hex[:6]}"
    actors = 3
    env = _compose_env({"ARL_CONFIG": SMOKE, "ARL_ROUTER_PORT": str(free_port()), "ARL_ACTORS": str(actors),
                        "ARL_CREDENTIALS_DIR": str(make_credentials_dir(tmp_path / "credentials"))})
    t0 = time.monotonic()
    if joined:
        _run(["docker", "swarm", "init", "--advertise-addr", "127.0.0.1"], timeout=120)
    try:
        _run(["docker", "stack", "deploy", "-c", str(COMPOSE_FILE), stack], timeout=120, env=env)
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while True:
            tasks = _swarm_tasks(stack)
            states = {name: sorted(t["Status"]["State"] for t in ts) for name, ts in tasks.items()}
            if len(tasks) == len(SERVICES) and all(set(v) == {"complete"} for v in states.values()):
                break
            assert time.monotonic() < deadline, (f"the stack did not complete in {RUN_TIMEOUT_S} s: {states}\n"
                                                 f"{_stack_logs(stack)}")
            time.sleep(2.0)
        took = time.monotonic() - t0
        assert {name: len(ts) for name, ts in tasks.items()} == {**dict.fromkeys(SERVICES, 1), "actor": actors}
        exits = {name: [t["Status"]["ContainerStatus"]["ExitCode"] for t in ts] for name, ts in tasks.items()}
        assert all(code == 0 for codes in exits.values() for code in codes), exits
        every_task = _run(["docker", "stack", "ps", "--format", "{{.Name}} {{.CurrentState}} {{.Error}}", stack],
                          timeout=30).stdout.splitlines()
        assert len(every_task) == len(SERVICES) - 1 + actors, every_task  # none failed and was restarted
        copy_volume(f"{stack}_runs", tmp_path)
        check_run_dir(tmp_path / "smoke", expected_counts(load_service_config(ROOT / SMOKE)))
        print(f"docker stack deploy (3 actors, smoke config): {took:.1f} s")
    finally:
        _run(["docker", "stack", "rm", stack], timeout=120, check=False)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (
                _run(["docker", "ps", "-aq", "--filter", f"label=com.docker.stack.namespace={stack}"],
                     timeout=30).stdout.strip()
                or _run(["docker", "network", "ls", "-q", "--filter", f"label=com.docker.stack.namespace={stack}"],
                        timeout=30).stdout.strip()):
            time.sleep(1.0)
        _run(["docker", "volume", "rm", f"{stack}_runs"], timeout=60, check=False)
        if joined:
            _run(["docker", "swarm", "leave", "--force"], timeout=120, check=False)
            _run(["docker", "network", "rm", "docker_gwbridge"], timeout=60, check=False)
    left = _run(["docker", "volume", "ls", "-q", "--filter", f"name={stack}"], timeout=30).stdout.split()
    assert not left, f"volumes left behind: {left}"


def _make_tls_dir(folder: Path) -> None:
    """A CA, a router certificate for the names clients use, and the two Zenoh config files."""
    folder.mkdir()

    def openssl(*args: str) -> None:
        _run(["openssl", *args], timeout=60)

    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(folder / "ca.key"), "-out",
            str(folder / "ca.crt"), "-days", "2", "-subj", "/CN=arl test CA",
            "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(folder / "router.key"), "-out",
            str(folder / "router.csr"), "-subj", "/CN=router")
    (folder / "ext.cnf").write_text("subjectAltName=DNS:router,DNS:localhost,IP:127.0.0.1\n"
                                    "extendedKeyUsage=serverAuth\nbasicConstraints=CA:FALSE\n")
    openssl("x509", "-req", "-in", str(folder / "router.csr"), "-CA", str(folder / "ca.crt"), "-CAkey",
            str(folder / "ca.key"), "-CAcreateserial", "-out", str(folder / "router.crt"), "-days", "2",
            "-extfile", str(folder / "ext.cnf"))
    (folder / "ca.key").unlink()  # what a deployment would not hand out
    (folder / "router.json5").write_text('{ transport: { link: { tls: { listen_private_key: '
                                         '"/etc/arl/zenoh/router.key", listen_certificate: '
                                         '"/etc/arl/zenoh/router.crt" } } } }\n')
    (folder / "client.json5").write_text('{ transport: { link: { tls: { root_ca_certificate: '
                                         '"/etc/arl/zenoh/ca.crt" } } } }\n')
    folder.chmod(0o755)  # the services run as uid 10001
    for f in folder.iterdir():
        f.chmod(0o644)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make certificates")
@pytest.mark.parametrize("project", [(SMOKE, ["service.zenoh.config_file=/etc/arl/zenoh/client.json5"], 2)],
                         indirect=True)
def test_compose_with_tls_through_the_zenoh_config_file_pass_through(
        images: dict[str, float], project: Project, tmp_path: Path) -> None:
    tls = tmp_path / "zenoh"
    _make_tls_dir(tls)
    project.env.update(ARL_ZENOH_DIR=str(tls), ARL_ZENOH_PROTOCOL="tls",
                       ARL_ROUTER_ARGS="--zenoh-config /etc/arl/zenoh/router.json5")
    files = ["-f", str(COMPOSE_FILE), "-f", str(COMPOSE_FILE.with_name("compose.zenoh-config.yaml"))]
    up = _run([*COMPOSE, "-p", project.name, *files, "up", "--no-build", "--scale", f"actor={project.actors}"],
              timeout=RUN_TIMEOUT_S, env=project.env, check=False)
    assert up.returncode == 0, up.stdout[-6000:] + up.stderr[-3000:]
    run_dir = project.results(tmp_path / "out")
    check_results(project, run_dir, project.containers())
    logs = _run([*COMPOSE, "-p", project.name, *files, "logs", "--no-color", "router"], timeout=60,
                env=project.env).stdout
    assert "router listening on tls/0.0.0.0:7447" in logs, logs


CHAOS = ["arl.iterations=40", "arl.adversary_episodes=12", "arl.protagonist_episodes=12",
         "service.max_lag_steps=48", "service.checkpoint_every_updates=60"]


@pytest.mark.parametrize("project", [(SMOKE, CHAOS, 2)], indirect=True)
def test_chaos_kills_of_every_service_and_an_actor_partition_leave_the_run_complete_with_exact_counts(
        images: dict[str, float], project: Project, tmp_path: Path) -> None:
    """During one compose run: a crash (SIGKILL) of an actor, each learner, the coordinator and the router, and
    an actor cut off its network for 5 s, in a random order (seeded) at random moments, each only while
    the run is under way. compose's `restart: on-failure` restarts what was killed; the run completes, its
    counts exact, its replays hold every transition they got once with no batch missing, every restart
    counted by Docker and visible in the run's metrics."""
    import random

    rng = random.Random(int(os.environ.get("ARL_CHAOS_SEED", "5")))
    t0 = time.monotonic()
    project.compose("up", "-d", "--no-build", "--scale", f"actor={project.actors}", timeout=120)
    deadline = time.monotonic() + RUN_TIMEOUT_S

    def running(service: str) -> list[dict[str, Any]]:
        return [c for c in project.containers() if c["Config"]["Labels"]["com.docker.compose.service"] == service
                and c["State"]["Status"] == "running"]

    def coordinator_log() -> str:
        return _run(["docker", "logs", running("coordinator")[0]["Id"]], timeout=30, check=False).stdout \
            if running("coordinator") else ""

    while "phase -> iteration 1" not in coordinator_log():  # under way: the first iteration is counted
        assert time.monotonic() < deadline, f"the run never got going\n{project.logs()}"
        time.sleep(0.5)
    network = f"{project.name}_default"
    faults = ["actor", "learner_protagonist", "learner_adversary", "coordinator", "router", "partition"]
    rng.shuffle(faults)
    done: list[tuple[str, str]] = []
    for fault in faults:
        time.sleep(rng.uniform(1.0, 4.0))
        if "done" in coordinator_log():
            break  # the run is over: what is left of the plan would not be a fault mid-run
        target = running("actor" if fault == "partition" else fault)
        assert target, f"no running {fault} to fault\n{project.logs()}"
        name = target[0]["Name"].lstrip("/")
        if fault == "partition":
            _run(["docker", "network", "disconnect", network, name], timeout=60)
            time.sleep(5.0)
            _run(["docker", "network", "connect", network, name], timeout=60)
        else:
            # A crash, as Docker sees one: every process of the container's user SIGKILLed from inside, so
            # the container exits non-zero (`docker kill` would count as a manual stop, never restarted).
            _run(["docker", "exec", name, "sh", "-c", "kill -9 -1"], timeout=60, check=False)
            while not any(c["Id"] == target[0]["Id"] and c["RestartCount"] > target[0]["RestartCount"]
                          for c in running(fault)):  # compose brings it back (restart: on-failure)
                assert time.monotonic() < deadline, f"{fault} was not restarted\n{project.logs()}"
                time.sleep(0.2)
        done.append((fault, name))
    assert len(done) >= 4, f"the run ended before most faults could happen: {done}"
    containers = project.wait_all_exited(max(10.0, deadline - time.monotonic()))
    took = time.monotonic() - t0
    run_dir = project.results(tmp_path)
    check_run_dir(run_dir, expected_counts(project.resolved()))
    # Exactly once through it all: each learner's replay holds what it ingested, no row twice, and no batch
    # lost in transit (a partition's and the router's losses were sent again). The actors' own counts are
    # not compared: a SIGKILLed actor logs none.
    check_replay_exactly_once(run_dir, actors_logged=False)
    by_name = {c["Name"].lstrip("/"): c for c in containers}
    for fault, name in done:
        state = by_name[name]
        assert state["State"]["ExitCode"] == 0, (name, state["State"])  # it finished the run after its restart
        if fault != "partition":
            assert state["RestartCount"] >= 1, (name, state["RestartCount"])
    events = [(m["event"], m["service"]) for m in metrics(run_dir) if m["kind"] == "membership"]
    for fault, _ in done:
        if fault in ("learner_protagonist", "learner_adversary"):
            assert events.count(("join", fault)) >= 2, (fault, events)  # its restart is in the metrics
    print(f"chaos run: {took:.1f} s, faults in order {[f for f, _ in done]}")
