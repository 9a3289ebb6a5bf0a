"""The access-control matrix at a real router (``python -m services.router``), on 127.0.0.1 only.

For each role's credentials: which keys it may publish on and subscribe to, what its queries reach, which
liveliness tokens it may declare; an unauthenticated client (or a wrong password) cannot connect. The
expected matrix is written out here (docs/reliability.md has the same table), not computed from
``common.credentials``: the test checks the router's behaviour, not the code's idea of it.
"""

from __future__ import annotations

import json
import os
import shutil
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

from common.credentials import PRINCIPALS, actor_principal, make_credentials
from common.service_config import ServiceConfig
from common.zenoh_session import ZenohSetupError, loopback_client_config, open_session
from tests.conftest import free_port

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
RUN = "sec"
P = f"arl/{RUN}"
BLOCK = zenoh.CongestionControl.BLOCK
# the per-actor principals of the fixture: actor a0's own, hardware actor h0's own (a1 has none)
OWN, HW_OWN = "actor.a0", "hardware_actor.h0"
EVERYONE = (*PRINCIPALS, OWN, HW_OWN)
ANY_ACTOR = {"actor", "hardware_actor"}  # the shared principals publish under any actor id

# key -> who may publish on it
PUBLISH = {
    f"{P}/phase": {"coordinator"},
    f"{P}/weights/protagonist": {"learner_protagonist"},
    f"{P}/weights/adversary": {"learner_adversary"},
    f"{P}/value/protagonist": {"learner_protagonist"},
    f"{P}/transitions/protagonist/a0": {*ANY_ACTOR, OWN},
    f"{P}/transitions/adversary/a0": {*ANY_ACTOR, OWN},
    f"{P}/episodes/a0": {*ANY_ACTOR, OWN},
    # an actor's own principal publishes under its id only
    f"{P}/transitions/protagonist/a1": ANY_ACTOR,
    f"{P}/transitions/adversary/a1": ANY_ACTOR,
    f"{P}/episodes/a1": ANY_ACTOR,
    f"{P}/transitions/protagonist/h0": {*ANY_ACTOR, HW_OWN},
    f"{P}/episodes/h0": {*ANY_ACTOR, HW_OWN},
    f"{P}/status/learner_protagonist/x": {"learner_protagonist"},
    # robots (docs/robot.md): only a hardware actor commands, only the driver reports, only the operator
    # confirms and releases the e-stop; anyone engages it
    f"{P}/robot/r0/command": {"hardware_actor", HW_OWN},
    f"{P}/robot/r0/reset": {"hardware_actor", HW_OWN},
    f"{P}/robot/r0/state": {"robot"},
    f"{P}/robot/r0/confirm": {"operator"},
    f"{P}/estop/engage": set(EVERYONE),
    f"{P}/estop/release": {"operator"},
}
# subscriber key expression -> who may subscribe there (and be sent what matches)
RECEIVE = {
    f"{P}/phase": {*ANY_ACTOR, OWN, HW_OWN, "learner_protagonist", "learner_adversary", "observer"},
    f"{P}/weights/*": {"coordinator", *ANY_ACTOR, OWN, HW_OWN},
    f"{P}/value/protagonist": {"coordinator", "learner_adversary"},
    f"{P}/transitions/protagonist/*": {"learner_protagonist"},
    f"{P}/transitions/adversary/*": {"learner_adversary"},
    f"{P}/episodes/*": {"coordinator"},
    # actors read what the learners' checkpoints hold (their retain buffers, services/actor/retain.py)
    f"{P}/status/learner_protagonist/*": {"coordinator", "observer", "operator", *ANY_ACTOR, OWN, HW_OWN},
    f"{P}/status/coordinator/*": {"coordinator", "observer", "operator"},
    f"{P}/robot/r0/command": {"robot"},
    f"{P}/robot/*/state": {"hardware_actor", HW_OWN, "operator"},
    f"{P}/robot/r0/confirm": {"robot"},
    f"{P}/estop/engage": {"robot"},
    f"{P}/estop/release": {"robot"},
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
    creds = make_credentials(tmp_path / "credentials", actors=["a0"], hardware_actors=["h0"])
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
    own = make_credentials(tmp_path / "own", actors=["actor-0"], hardware_actors=["hw-actor-0"])
    assert sorted(p.name for p in own.iterdir()) == sorted(
        [*names, "actor.actor-0.password", "hardware_actor.hw-actor-0.password"])
    assert all(stat.S_IMODE(f.stat().st_mode) == 0o600 for f in own.iterdir())
    make_credentials(own)  # made again without them: no stale file of its own is left for an actor to pick
    assert sorted(p.name for p in own.iterdir()) == names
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
        senders = {p: _client(router.port, creds, p) for p in EVERYONE}
        sessions += senders.values()
        for expr in RECEIVE:
            for p in EVERYONE:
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
    learner = _client(router.port, creds, "learner_protagonist")
    own = _client(router.port, creds, OWN)  # actor a0's own principal
    hw_own = _client(router.port, creds, HW_OWN)
    seen: list[str] = []
    tokens = []
    try:
        coordinator.declare_queryable(f"{P}/weights/protagonist",
                                      lambda q: q.reply(f"{P}/weights/protagonist", b"real"))
        coordinator.declare_queryable(f"{P}/weights/adversary",
                                      lambda q: q.reply(f"{P}/weights/adversary", b"real-adversary"))
        coordinator.declare_queryable(f"{P}/phase", lambda q: q.reply(f"{P}/phase", b"real-phase"))
        coordinator.declare_queryable(f"{P}/tickets/*", lambda q: q.reply(str(q.key_expr), b"ids"))
        actor.declare_queryable(f"{P}/tickets/a0", lambda q: q.reply(f"{P}/tickets/a0", b"fake-ids"))
        # A leaked actor credential tries to answer for the coordinator, and to look like it.
        actor.declare_queryable(f"{P}/weights/protagonist", lambda q: q.reply(f"{P}/weights/protagonist", b"fake"))
        actor.declare_queryable(f"{P}/phase", lambda q: q.reply(f"{P}/phase", b"fake-phase"))
        actor.declare_queryable(f"{P}/status/actor/s0", lambda q: q.reply(f"{P}/status/actor/s0", b"status"))
        own.declare_queryable(f"{P}/status/actor/a0", lambda q: q.reply(f"{P}/status/actor/a0", b"own-status"))
        own.declare_queryable(f"{P}/status/actor/a1", lambda q: q.reply(f"{P}/status/actor/a1", b"posing-as-a1"))
        coordinator.liveliness().declare_subscriber(f"{P}/alive/**", lambda s: seen.append(str(s.key_expr)),
                                                    history=True)
        tokens.append(actor.liveliness().declare_token(f"{P}/alive/actor/s0"))
        tokens.append(actor.liveliness().declare_token(f"{P}/alive/coordinator/fake"))
        tokens += [own.liveliness().declare_token(f"{P}/alive/actor/{a}") for a in ("a0", "a1")]
        tokens += [hw_own.liveliness().declare_token(f"{P}/alive/{kind}/{a}")
                   for kind in ("actor", "hardware") for a in ("h0", "h1")]
        time.sleep(1.5)

        def answers(session: zenoh.Session, key: str) -> list[bytes]:
            return sorted(r.ok.payload.to_bytes() for r in session.get(key, timeout=1.5) if r.ok is not None)

        assert answers(asker, f"{P}/weights/protagonist") == [b"real"]
        assert answers(asker, f"{P}/phase") == [b"real-phase"]
        assert answers(asker, f"{P}/tickets/a0") == [b"ids"]  # the coordinator's, never another actor's
        assert answers(observer, f"{P}/tickets/a0") == []
        assert answers(observer, f"{P}/status/**") == [b"own-status", b"status"]  # the wildcard `arl status` uses
        assert answers(observer, f"{P}/weights/protagonist") == []  # an observer reads status and phase only
        assert answers(asker, f"{P}/status/**") == []  # an actor asks only its own kind
        # a restarted learner asks which version of its own role the run holds, and no other's
        assert answers(learner, f"{P}/weights/protagonist") == [b"real"]
        assert answers(learner, f"{P}/weights/adversary") == []
        assert answers(asker, f"{P}/weights/adversary") == [b"real-adversary"]  # (it is served)
        # an actor's own principal asks for its own tickets only, and answers its own status queries
        assert answers(own, f"{P}/tickets/a0") == [b"ids"]
        assert answers(own, f"{P}/tickets/a1") == []
        assert answers(hw_own, f"{P}/tickets/h0") == [b"ids"]
        assert answers(actor, f"{P}/status/actor/a1") == []  # the healthcheck's query, as the shared actor
        assert answers(actor, f"{P}/status/actor/a0") == [b"own-status"]
        assert sorted(seen) == [f"{P}/alive/{key}" for key in ("actor/a0", "actor/h0", "actor/s0", "hardware/h0")]
    finally:
        for t in tokens:
            t.undeclare()
        for s in (coordinator, actor, asker, observer, learner, own, hw_own):
            s.close()


def test_an_actors_own_credentials_publish_only_under_its_own_id(tmp_path: Path) -> None:
    """What ``arl run`` gives its actors: with actor-0's own principal, transitions and episode reports
    under actor-1's keys are denied at the router (the learners' and the coordinator's subscribers get
    nothing of them), its own go through; the shared ``actor`` principal (compose's replicas) still
    publishes under any id."""
    creds = make_credentials(tmp_path / "credentials", actors=["actor-0", "actor-1"])
    assert actor_principal(creds, "actor-0") == "actor.actor-0"
    assert actor_principal(creds, "actor-7") == "actor"  # no file of its own: the shared one
    assert actor_principal(creds, "actor-0", hardware=True) == "hardware_actor"
    router = Router(tmp_path, credentials=str(creds))
    got: list[tuple[str, str]] = []  # (key, sender)
    sessions: list[zenoh.Session] = []
    try:
        router.wait_listening()
        for receiver, expr in (("learner_protagonist", f"{P}/transitions/protagonist/*"),
                               ("learner_adversary", f"{P}/transitions/adversary/*"),
                               ("coordinator", f"{P}/episodes/*")):
            s = _client(router.port, creds, receiver)
            sessions.append(s)
            s.declare_subscriber(expr, lambda sample: got.append((str(sample.key_expr),
                                                                  sample.payload.to_bytes().decode())))
        senders = {p: _client(router.port, creds, p) for p in ("actor.actor-0", "actor")}
        sessions += senders.values()
        keys = [f"{P}/{kind}/{a}" for a in ("actor-0", "actor-1")
                for kind in ("transitions/protagonist", "transitions/adversary", "episodes")]
        # declared publishers, as the actor declares them
        publishers = {(p, key): s.declare_publisher(key, congestion_control=BLOCK)
                      for p, s in senders.items() for key in keys}
        time.sleep(1.5)
        for (p, _key), pub in publishers.items():
            for _ in range(3):
                pub.put(p.encode())
        time.sleep(1.5)
    finally:
        for s in sessions:
            s.close()
        router.stop()
    own = [f"{P}/{kind}/actor-0" for kind in ("transitions/protagonist", "transitions/adversary", "episodes")]
    assert sorted(got) == sorted([(key, "actor.actor-0") for key in own for _ in range(3)]
                                 + [(key, "actor") for key in keys for _ in range(3)]), got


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


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make certificates")
def test_tls_and_mutual_tls_work_together_with_the_credentials(tmp_path: Path) -> None:
    """The router's TLS (and mTLS) config file plus the run's credentials: a TLS client with the right
    password connects and is subject to the access-control list; one without a password, or without a
    client certificate under mTLS, is refused."""
    certs = tmp_path / "certs"
    certs.mkdir()

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)

    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(certs / "ca.key"), "-out",
            str(certs / "ca.crt"), "-days", "2", "-subj", "/CN=arl test CA",
            "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    for name, ext in (("router", "subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth\n"),
                      ("client", "extendedKeyUsage=clientAuth\n")):
        openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(certs / f"{name}.key"), "-out",
                str(certs / f"{name}.csr"), "-subj", f"/CN={name}")
        (certs / f"{name}.cnf").write_text(ext + "basicConstraints=CA:FALSE\n")
        openssl("x509", "-req", "-in", str(certs / f"{name}.csr"), "-CA", str(certs / "ca.crt"), "-CAkey",
                str(certs / "ca.key"), "-CAcreateserial", "-out", str(certs / f"{name}.crt"), "-days", "2",
                "-extfile", str(certs / f"{name}.cnf"))
    creds = make_credentials(tmp_path / "credentials")
    for mtls in (False, True):
        router_file = tmp_path / f"router-{mtls}.json5"
        router_file.write_text(json.dumps({"transport": {"link": {"tls": {
            "listen_private_key": str(certs / "router.key"), "listen_certificate": str(certs / "router.crt"),
            "root_ca_certificate": str(certs / "ca.crt"), "enable_mtls": mtls}}}}))
        client_tls: dict[str, object] = {"root_ca_certificate": str(certs / "ca.crt"), "enable_mtls": mtls}
        if mtls:
            client_tls.update(connect_private_key=str(certs / "client.key"),
                              connect_certificate=str(certs / "client.crt"))
        client_file = tmp_path / f"client-{mtls}.json5"
        client_file.write_text(json.dumps({"transport": {"link": {"tls": client_tls}}}))
        bare_file = tmp_path / f"bare-{mtls}.json5"  # the CA only: no client certificate
        bare_file.write_text(json.dumps({"transport": {"link": {"tls": {"root_ca_certificate": str(certs / "ca.crt"),
                                                                         "enable_mtls": mtls}}}}))
        port = free_port()
        cfg = _config(tmp_path, credentials=str(creds))
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.router", "--listen", f"tls/127.0.0.1:{port}", "--config", str(cfg),
             "--zenoh-config", str(router_file)],
            cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            assert proc.stdout is not None
            assert proc.stdout.readline().startswith("router listening on tls/"), proc.stdout.read()
            ep = [f"tls/127.0.0.1:{port}"]

            def service(config_file: Path, principal: str | None, **kw: object) -> ServiceConfig:
                svc = ServiceConfig(run_id=RUN, credentials=str(creds), **kw)  # type: ignore[arg-type]
                svc.zenoh.config_file = str(config_file)
                svc.zenoh.connect_timeout_ms = 3000
                return svc

            got: list[bytes] = []
            actor_cfg = service(client_file, "actor")
            with open_session(actor_cfg.zenoh_client(ep, "actor")) as actor, \
                    open_session(actor_cfg.zenoh_client(ep, "actor")) as reader, \
                    open_session(service(client_file, "coordinator").zenoh_client(ep, "coordinator")) as coord:
                reader.declare_subscriber(f"{P}/phase", lambda s, got=got: got.append(s.payload.to_bytes()))
                time.sleep(1.0)
                actor.put(f"{P}/phase", b"fake", congestion_control=BLOCK)  # an actor may not: denied
                coord.put(f"{P}/phase", b"real", congestion_control=BLOCK)
                deadline = time.monotonic() + 10
                while b"real" not in got and time.monotonic() < deadline:
                    time.sleep(0.05)
                time.sleep(0.3)
            assert got == [b"real"], got
            with pytest.raises(ZenohSetupError):  # TLS but no password
                open_session(service(client_file, None, insecure=True).zenoh_client(ep)).close()
            if mtls:
                with pytest.raises(ZenohSetupError):  # a password but no client certificate
                    open_session(service(bare_file, "actor").zenoh_client(ep, "actor")).close()
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=30)
