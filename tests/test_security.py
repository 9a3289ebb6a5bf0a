"""The access-control matrix at a real router (``python -m services.router``), on 127.0.0.1 only.

For each role's credentials: which keys it may publish on and subscribe to, what its queries reach, which
liveliness tokens it may declare; an unauthenticated client (or a wrong password) cannot connect. The
expected matrix is written out here (docs/reliability.md has the same table), not computed from
``common.credentials``: the test checks the router's behaviour, not the code's idea of it.
"""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
import zenoh

from common.credentials import PRINCIPALS, make_credentials
from common.service_config import ServiceConfig
from common.zenoh_session import ZenohSetupError, loopback_client_config, open_session
from tests.conftest import free_port

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
RUN = "sec"
P = f"arl/{RUN}"
BLOCK = zenoh.CongestionControl.BLOCK

# key -> who may publish on it
PUBLISH = {
    f"{P}/phase": {"coordinator"},
    f"{P}/weights/protagonist": {"learner_protagonist"},
    f"{P}/weights/adversary": {"learner_adversary"},
    f"{P}/value/protagonist": {"learner_protagonist"},
    f"{P}/transitions/protagonist/a0": {"actor"},
    f"{P}/transitions/adversary/a0": {"actor"},
    f"{P}/episodes/a0": {"actor"},
    f"{P}/status/learner_protagonist/x": {"learner_protagonist"},
}
# subscriber key expression -> who may subscribe there (and be sent what matches)
RECEIVE = {
    f"{P}/phase": {"actor", "learner_protagonist", "learner_adversary", "observer"},
    f"{P}/weights/*": {"coordinator", "actor"},
    f"{P}/value/protagonist": {"coordinator", "learner_adversary"},
    f"{P}/transitions/protagonist/*": {"learner_protagonist"},
    f"{P}/transitions/adversary/*": {"learner_adversary"},
    f"{P}/episodes/*": {"coordinator"},
    f"{P}/status/learner_protagonist/*": {"coordinator", "observer"},
    f"{P}/**": set(),
}


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


def _config(tmp: Path, **service: object) -> Path:
    cfg = yaml.safe_load(SMOKE.read_text())
    cfg["service"].update(run_id=RUN, **service)
    path = tmp / "config.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


class Router:
    def __init__(self, tmp: Path, *extra: str, **service: object) -> None:
        self.port = free_port()
        self.config = _config(tmp, **service)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.router", "--listen", f"tcp/127.0.0.1:{self.port}",
             "--config", str(self.config), *extra],
            cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def wait_listening(self) -> str:
        assert self.proc.stdout is not None
        lines = []
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if line.startswith("router: "):
                return "".join(lines)
        raise AssertionError("router did not come up: " + "".join(lines))

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=30)
        return out


@pytest.fixture
def secured(tmp_path: Path) -> Iterator[tuple[Router, Path]]:
    creds = make_credentials(tmp_path / "credentials")
    router = Router(tmp_path, credentials=str(creds))
    try:
        router.wait_listening()
        yield router, creds
    finally:
        router.stop()


def _client(port: int, creds: Path, principal: str) -> zenoh.Session:
    svc = ServiceConfig(run_id=RUN, credentials=str(creds))
    return open_session(svc.zenoh_client([f"tcp/127.0.0.1:{port}"], principal))


def test_credentials_are_private_files_one_per_principal(tmp_path: Path) -> None:
    creds = make_credentials(tmp_path / "c")
    assert stat.S_IMODE(creds.stat().st_mode) == 0o700
    names = sorted(p.name for p in creds.iterdir())
    assert names == sorted([*(f"{p}.password" for p in PRINCIPALS), "passwords"])
    for f in creds.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    first = (creds / "actor.password").read_text()
    make_credentials(tmp_path / "c")
    assert (creds / "actor.password").read_text() != first  # fresh each time
    (creds / "actor.password").chmod(0o644)
    svc = ServiceConfig(run_id=RUN, credentials=str(creds))
    with pytest.raises(RuntimeError, match="readable by others"):
        svc.zenoh_client(None, "actor")
    with pytest.raises(RuntimeError, match="service\\.credentials is not set"):
        ServiceConfig(run_id=RUN).zenoh_client(None, "actor")


def test_unauthenticated_and_wrong_password_clients_cannot_connect(secured: tuple[Router, Path]) -> None:
    router, creds = secured
    with pytest.raises(ZenohSetupError):
        open_session(loopback_client_config(router.port, connect_timeout_ms=1500)).close()
    wrong = {"transport/auth/usrpwd/user": "actor", "transport/auth/usrpwd/password": "guess"}
    with pytest.raises(ZenohSetupError):
        open_session(loopback_client_config(router.port, connect_timeout_ms=1500, overrides=wrong)).close()
    stolen = {"transport/auth/usrpwd/user": "coordinator",  # another role's name with the actor's password
              "transport/auth/usrpwd/password": (creds / "actor.password").read_text().strip()}
    with pytest.raises(ZenohSetupError):
        open_session(loopback_client_config(router.port, connect_timeout_ms=1500, overrides=stolen)).close()
    with _client(router.port, creds, "actor"):  # the right one connects
        pass


def test_each_role_publishes_and_receives_only_what_the_matrix_allows(secured: tuple[Router, Path]) -> None:
    router, creds = secured
    sessions: list[zenoh.Session] = []
    got: set[tuple[str, str, str, str]] = set()  # (receiver, expression, key, sender)
    try:
        senders = {p: _client(router.port, creds, p) for p in PRINCIPALS}
        sessions += senders.values()
        for expr in RECEIVE:
            for p in PRINCIPALS:
                s = _client(router.port, creds, p)  # one session per subscription: no local cross-talk
                sessions.append(s)

                def on(sample: zenoh.Sample, p: str = p, expr: str = expr) -> None:
                    got.add((p, expr, str(sample.key_expr), sample.payload.to_bytes().decode()))
                s.declare_subscriber(expr, on)
        time.sleep(1.5)  # declarations reach the router and the publishers
        for key in PUBLISH:
            for p, s in senders.items():
                s.put(key, p.encode(), congestion_control=BLOCK)
        time.sleep(1.5)
    finally:
        for s in sessions:
            s.close()
    expected = {(r, expr, key, q) for expr, receivers in RECEIVE.items() for key, publishers in PUBLISH.items()
                for r in receivers for q in publishers if zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(key))}
    assert got == expected, {"unexpected": sorted(got - expected), "missing": sorted(expected - got)}


def test_queries_and_liveliness_follow_the_matrix(secured: tuple[Router, Path]) -> None:
    router, creds = secured
    coordinator = _client(router.port, creds, "coordinator")
    actor = _client(router.port, creds, "actor")
    asker = _client(router.port, creds, "actor")
    observer = _client(router.port, creds, "observer")
    seen: list[str] = []
    tokens = []
    try:
        coordinator.declare_queryable(f"{P}/weights/protagonist",
                                      lambda q: q.reply(f"{P}/weights/protagonist", b"real"))
        coordinator.declare_queryable(f"{P}/phase", lambda q: q.reply(f"{P}/phase", b"real-phase"))
        # A leaked actor credential tries to answer for the coordinator, and to look like it.
        actor.declare_queryable(f"{P}/weights/protagonist", lambda q: q.reply(f"{P}/weights/protagonist", b"fake"))
        actor.declare_queryable(f"{P}/phase", lambda q: q.reply(f"{P}/phase", b"fake-phase"))
        actor.declare_queryable(f"{P}/status/actor/a0", lambda q: q.reply(f"{P}/status/actor/a0", b"status"))
        coordinator.liveliness().declare_subscriber(f"{P}/alive/**", lambda s: seen.append(str(s.key_expr)),
                                                    history=True)
        tokens.append(actor.liveliness().declare_token(f"{P}/alive/actor/a0"))
        tokens.append(actor.liveliness().declare_token(f"{P}/alive/coordinator/fake"))
        time.sleep(1.5)

        def answers(session: zenoh.Session, key: str) -> list[bytes]:
            return sorted(r.ok.payload.to_bytes() for r in session.get(key, timeout=1.5) if r.ok is not None)

        assert answers(asker, f"{P}/weights/protagonist") == [b"real"]
        assert answers(asker, f"{P}/phase") == [b"real-phase"]
        assert answers(observer, f"{P}/status/**") == [b"status"]  # the wildcard `arl status` uses
        assert answers(observer, f"{P}/weights/protagonist") == []  # an observer reads status and phase only
        assert answers(asker, f"{P}/status/**") == []  # an actor asks only its own kind
        assert seen == [f"{P}/alive/actor/a0"]
    finally:
        for t in tokens:
            t.undeclare()
        for s in (coordinator, actor, asker, observer):
            s.close()


def test_the_router_refuses_a_secure_config_without_credentials_and_says_when_it_is_open(tmp_path: Path) -> None:
    router = Router(tmp_path)
    out, _ = router.proc.communicate(timeout=60)
    assert router.proc.returncode == 2 and "service.credentials is not set" in out, out
    router = Router(tmp_path, insecure=True)
    try:
        out = router.wait_listening()
        assert "INSECURE" in out, out
        with open_session(loopback_client_config(router.port)):  # open mode: anyone connects
            pass
    finally:
        router.stop()
