"""``arl operator RUN``: the terminal of the person beside the robot (docs/robot.md section 5).

It shows each robot's state as it changes, and asks for what only a person can do, one robot at a time:
"robot iiwa-0: entangle the S at start train/3, then press Enter" once the driver's scripted reset has
moved the arm at safe speed to the start's configuration; "protective stop (collision): clear it, then
press Enter". Enter sends the :class:`ResetConfirm` for exactly the reset (or stop) shown.

:class:`OperatorConsole` is the interface (the robots' latest status, what is asked now, the answer);
:func:`run_console` is the terminal loop over it, with the input and output functions as parameters so
that the tests drive exactly what the terminal does. It logs in as the ``operator`` principal.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common.keys import RunKeys
from common.messages import DropCounter
from common.robot_protocol import DriverStatus, ResetConfirm, decode_robot_or_drop, encode_robot
from common.service_config import load_service_config
from common.zenoh_session import open_session


@dataclass(frozen=True)
class Ask:
    """What the operator is asked to do now for one robot."""

    robot_id: str
    state: str
    reset_seq: int
    prompt: str

    def text(self) -> str:
        prompt = self.prompt.removesuffix(", then confirm")
        return f"robot {self.robot_id}: {prompt}, then press Enter"


class OperatorConsole:
    """The robots of a run as the operator sees them, over an open session (principal ``operator``)."""

    def __init__(self, session: zenoh.Session, keys: RunKeys, name: str) -> None:
        self.keys, self.name = keys, name
        self.drops = DropCounter()
        self.cond = threading.Condition()
        self.robots: dict[str, DriverStatus] = {}
        self.version = 0
        self._session = session
        session.declare_subscriber(keys.robot_sub("driver_status"), self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        msg = decode_robot_or_drop(sample.payload.to_bytes(), DriverStatus, self.drops)
        if msg is None or str(sample.key_expr) != self.keys.robot(msg.robot_id, "driver_status"):
            return
        with self.cond:
            old = self.robots.get(msg.robot_id)
            self.robots[msg.robot_id] = msg
            if old is None or (old.state, old.reason, old.operator_prompt) != (msg.state, msg.reason,
                                                                             msg.operator_prompt):
                self.version += 1
                self.cond.notify_all()

    def asks(self) -> list[Ask]:
        """What the robots ask of a person now (robots in ``awaiting_operator`` or ``protective_stop``)."""
        with self.cond:
            return [Ask(r, st.state, st.reset_seq, st.operator_prompt) for r, st in sorted(self.robots.items())
                    if st.state in ("awaiting_operator", "protective_stop") and st.operator_prompt]

    def confirm(self, ask: Ask) -> None:
        """The operator did what ``ask`` said: confirm that very reset (or protective stop)."""
        self._session.put(self.keys.robot(ask.robot_id, "confirm"),
                          encode_robot(ResetConfirm(robot_id=ask.robot_id, reset_seq=ask.reset_seq,
                                                    time=time.time(), operator=self.name)))

    def wait_change(self, since: int, timeout_s: float) -> int:
        with self.cond:
            self.cond.wait_for(lambda: self.version != since, timeout_s)
            return self.version

    def lines(self) -> list[str]:
        with self.cond:
            return [f"robot {r}: {st.state} ({st.reason})" for r, st in sorted(self.robots.items())]


def run_console(console: OperatorConsole, read: Callable[[str], str], write: Callable[[str], None],
                stop: threading.Event) -> int:
    """The terminal loop: print changes; ask, one at a time, what the robots need; Enter confirms it.
    Returns the number of confirmations sent."""
    sent = 0
    seen = -1
    done: set[tuple[str, int, str]] = set()
    while not stop.is_set():
        version = console.wait_change(seen, 0.5)
        if version != seen:
            seen = version
            for line in console.lines():
                write(line)
        for ask in console.asks():
            if (ask.robot_id, ask.reset_seq, ask.state) in done:
                continue
            read(ask.text())
            if stop.is_set():
                break
            console.confirm(ask)
            done.add((ask.robot_id, ask.reset_seq, ask.state))
            sent += 1
            write(f"robot {ask.robot_id}: confirmed")
    return sent


def main(target: str | Path, connect: list[str] | None = None, overrides: list[str] | tuple[str, ...] = (),
         credentials: str | None = None) -> int:
    path = Path(target)
    cfg = load_service_config(path / "config.yaml" if path.is_dir() else path, overrides)
    if credentials is not None:
        cfg.service.credentials = credentials
    zc = cfg.service.zenoh_client(connect, "operator")
    stop = threading.Event()
    with open_session(zc) as session:
        console = OperatorConsole(session, RunKeys(cfg.service.run_id), "arl-operator")
        print(f"arl operator: run {cfg.service.run_id!r}; Ctrl-C to leave", flush=True)
        try:
            run_console(console, input, lambda text: print(text, flush=True), stop)
        except (KeyboardInterrupt, EOFError):
            stop.set()
    return 0
