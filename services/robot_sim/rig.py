"""A simulated robot with its own secure router on 127.0.0.1, and a hardware env on it: what the robot
tests (tests/test_robot.py) and the robot figures (bench/robot.py) both stand on.

:class:`Rig` starts a router with the run's credentials and access control (``services.router``) and the
simulated robot (``services.robot_sim``) as real processes; :func:`hardware_env` is an actor's hardware
env on it, in the caller's process.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import yaml
import zenoh

from common.credentials import make_credentials
from common.keys import RunKeys
from common.messages import DropCounter
from common.service_config import ServiceRunConfig, load_service_config
from common.zenoh_session import open_session
from services.actor.hardware import HardwareEnv, RobotLink
from services.launch import _free_port

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "robot-smoke.yaml"
RUN = "robot-test"
ROBOT = "iiwa-test"


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


class Rig:
    """A secure router, the simulated robot (a process), and the run's config (``configs/robot-smoke.yaml``
    with ``robot`` overrides), on 127.0.0.1."""

    def __init__(self, tmp: Path, **robot: object) -> None:
        self.tmp = tmp
        self.port = _free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.creds = make_credentials(tmp / "credentials")
        cfg = yaml.safe_load(CONFIG.read_text())
        cfg["service"].update(run_id=RUN, credentials=str(self.creds), router_port=self.port)
        cfg["service"]["robot"].update(robot_id=ROBOT, **robot)
        self.config_path = tmp / "config.yaml"
        self.config_path.write_text(yaml.safe_dump(cfg))
        self.cfg: ServiceRunConfig = load_service_config(self.config_path)
        self.keys = RunKeys(RUN)
        self.router = subprocess.Popen([sys.executable, "-m", "services.router", "--listen", self.endpoint,
                                        "--config", str(self.config_path)], cwd=ROOT, env=_env(),
                                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self._wait_router()
        self.robot_log = tmp / "robot.log"
        self.robot = self._start_robot()

    def _wait_router(self) -> None:
        assert self.router.stdout is not None
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            line = self.router.stdout.readline()
            if line.startswith("router: "):
                return
        raise RuntimeError("the router did not come up")

    def _start_robot(self) -> subprocess.Popen[bytes]:
        log = self.robot_log.open("ab")
        return subprocess.Popen([sys.executable, "-m", "services.robot_sim", "--config", str(self.config_path),
                                 "--connect", self.endpoint, "--run-dir", str(self.tmp)],
                                cwd=ROOT, env=_env(), stdout=log, stderr=subprocess.STDOUT)

    def session(self, principal: str) -> zenoh.Session:
        return open_session(self.cfg.service.zenoh_client([self.endpoint], principal))

    def log(self) -> str:
        return self.robot_log.read_text()

    def close(self) -> None:
        for proc in (self.robot, self.router):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in (self.robot, self.router):
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)


def hardware_env(rig: Rig, session: zenoh.Session, stop: threading.Event, lines: list[str]) -> HardwareEnv:
    """An actor's hardware env on the rig's robot, once the driver's status reaches ``session``."""
    link = RobotLink(session, rig.keys, ROBOT, DropCounter())
    deadline = time.monotonic() + 30
    while link.status is None and time.monotonic() < deadline:
        time.sleep(0.05)  # the driver is up and its status reaches us
    if link.status is None:
        raise RuntimeError(f"no status from the simulated robot in 30 s; its log:\n{rig.log()}")
    return HardwareEnv(link, rig.cfg.service.robot, rig.cfg.env.kwargs, stop, lines.append)
