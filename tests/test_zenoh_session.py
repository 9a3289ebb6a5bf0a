"""Zenoh set-up: the config mapping, and real sessions on 127.0.0.1 with multicast off.

Every session is closed by ``with`` (or the fixture's ``finally``); every wait has a timeout.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
import zenoh

from common import zenoh_session
from common.config import ConfigError, parse
from common.keys import RunKeys
from common.messages import (
    RunShape,
    Status,
    TransitionBatch,
    decode_as,
    encode,
)
from common.zenoh_session import (
    ZenohConfig,
    ZenohSetupError,
    endpoint,
    loopback_client_config,
    loopback_router_config,
    open_loopback_router,
    open_session,
    to_zenoh_config,
)

if TYPE_CHECKING:
    from conftest import LoopbackRouter

WAIT = 5.0  # seconds: any wait for a message, a token or a match
RUN = "zt"
KEYS = RunKeys(RUN)
SHAPE = RunShape(RUN, 3, 2)


def get_json(zc: zenoh.Config, key: str) -> Any:
    return json.loads(zc.get_json(key))


def wait_matching(pub: zenoh.Publisher) -> None:
    assert zenoh_session.wait_matching(pub, WAIT), "no subscriber matched in time"


def batch(n: int = 8) -> TransitionBatch:
    rng = np.random.default_rng(3)
    return TransitionBatch(
        run_id=RUN, role="protagonist", actor_id="actor-1", seq=0, iteration=0, phase="protagonist",
        episode_ids=np.zeros(n, np.int64), policy_versions=np.ones(n, np.int64),
        obs=rng.standard_normal((n, 3)), actions=rng.uniform(-1, 1, (n, 2)), rewards=rng.standard_normal(n),
        next_obs=rng.standard_normal((n, 3)), terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
    )


# --- config ---------------------------------------------------------------------------------------------
def test_defaults_are_a_loopback_client_with_scouting_off() -> None:
    cfg = ZenohConfig()
    assert cfg.validate() == []
    zc = to_zenoh_config(cfg)
    assert get_json(zc, "mode") == "client"
    assert get_json(zc, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get_json(zc, "scouting/multicast/enabled") is False
    assert get_json(zc, "scouting/gossip/enabled") is False
    assert get_json(zc, "transport/link/tx/lease") == 1000
    assert get_json(zc, "connect/timeout_ms") == 10_000
    assert get_json(zc, "transport/link/rx/max_message_size") == 33 * 1024 * 1024
    assert get_json(zc, "scouting/delay") == 0


def test_loopback_router_config_listens_on_loopback_only() -> None:
    zc = to_zenoh_config(loopback_router_config(7777))
    assert get_json(zc, "mode") == "router"
    assert get_json(zc, "listen/endpoints") == ["tcp/127.0.0.1:7777"]
    assert get_json(zc, "connect/endpoints") == []


def test_parsed_from_a_config_dict_with_every_error_listed() -> None:
    cfg = parse(ZenohConfig, {"mode": "peer", "connect": ["tcp/10.0.0.1:7447"], "listen": ["tcp/0.0.0.0:0"],
                              "lease_ms": 3000, "overrides": {"transport/shared_memory/enabled": False}})
    assert cfg.mode == "peer" and cfg.lease_ms == 3000
    with pytest.raises(ConfigError) as info:
        parse(ZenohConfig, {"mode": "router", "connect": ["localhost"], "lease_ms": 0, "connect_timeout_ms": -2,
                            "config_file": "/nonexistent/zenoh.json5"})
    text = "\n".join(info.value.errors)
    for needle in ["connect[0]", "listen: a router needs", "config_file", "connect_timeout_ms", "lease_ms"]:
        assert needle in text, (needle, text)
    for bad in [{"mode": "broker"}, {"multicast": True}]:
        with pytest.raises(ConfigError):
            parse(ZenohConfig, bad)


def test_client_without_endpoints_is_refused() -> None:
    assert ZenohConfig(connect=[]).validate() == [
        "connect: a client needs an endpoint to connect to (or multicast_scouting)"]
    with pytest.raises(ZenohSetupError):
        to_zenoh_config(ZenohConfig(connect=[]))


def test_file_then_fields_then_overrides(tmp_path: Path) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text('{ adminspace: { enabled: true }, transport: { link: { tx: { lease: 5000 } } },\n'
                    '  // a comment: JSON5\n  scouting: { multicast: { enabled: true } } }')
    from_file = to_zenoh_config(ZenohConfig(config_file=str(path), lease_ms=None))
    assert get_json(from_file, "adminspace/enabled") is True  # passed through
    assert get_json(from_file, "transport/link/tx/lease") == 5000  # None: left to the file
    assert get_json(from_file, "scouting/multicast/enabled") is False  # always written from the fields
    assert get_json(to_zenoh_config(ZenohConfig(config_file=str(path))), "transport/link/tx/lease") == 1000
    overridden = to_zenoh_config(ZenohConfig(config_file=str(path), overrides={"transport/link/tx/lease": 2000}))
    assert get_json(overridden, "transport/link/tx/lease") == 2000


def test_bad_override_is_a_setup_error() -> None:
    with pytest.raises(ZenohSetupError, match="no/such/key"):
        to_zenoh_config(ZenohConfig(overrides={"no/such/key": 1}))


def test_endpoint_formatting() -> None:
    assert endpoint("127.0.0.1", 7447) == "tcp/127.0.0.1:7447"
    assert endpoint("::1", 7447) == "tcp/[::1]:7447"
    assert endpoint("router", 7448, "tls") == "tls/router:7448"


# --- real sessions ------------------------------------------------------------------------------------------
def test_wait_matching_times_out_without_subscribers(router_port: int) -> None:
    with open_session(loopback_client_config(router_port)) as session:
        pub = session.declare_publisher(KEYS.phase)
        t0 = time.monotonic()
        assert zenoh_session.wait_matching(pub, 0.1) is False
        assert 0.09 < time.monotonic() - t0 < WAIT


def test_router_opens_quickly(port: int) -> None:
    t0 = time.monotonic()
    with open_loopback_router(port):
        assert time.monotonic() - t0 < 0.3  # no scouting delay


def test_client_without_a_router_fails_fast(port: int) -> None:
    t0 = time.monotonic()
    with pytest.raises(ZenohSetupError, match="client"):
        open_session(loopback_client_config(port, connect_timeout_ms=0))
    assert time.monotonic() - t0 < WAIT


def test_client_waits_for_its_connect_timeout(port: int) -> None:
    t0 = time.monotonic()
    with pytest.raises(ZenohSetupError):
        open_session(loopback_client_config(port, connect_timeout_ms=300))
    assert 0.25 < time.monotonic() - t0 < WAIT


def test_router_port_in_use_is_a_setup_error(loopback_router: LoopbackRouter) -> None:
    with pytest.raises(ZenohSetupError):
        open_loopback_router(loopback_router.port)
    with socket.socket() as s:  # and a port taken by anything else
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(ZenohSetupError):
            open_loopback_router(s.getsockname()[1])


def test_encoded_batch_travels_from_client_to_client_through_the_router(router_port: int) -> None:
    received: queue.Queue[tuple[str, bytes]] = queue.Queue()
    with open_session(loopback_client_config(router_port)) as learner, \
            open_session(loopback_client_config(router_port)) as actor:
        # the callback only hands off: a slow callback under CongestionControl.BLOCK throttles every subscriber
        learner.declare_subscriber(KEYS.transitions_sub("protagonist"),
                                   lambda s: received.put((str(s.key_expr), s.payload.to_bytes())))
        pub = actor.declare_publisher(KEYS.transitions("protagonist", "actor-1"))
        wait_matching(pub)
        sent = batch()
        pub.put(encode(sent))
        key, data = received.get(timeout=WAIT)
    assert KEYS.actor_of(key) == "actor-1"
    out = decode_as(data, SHAPE, TransitionBatch)
    assert out.actor_id == "actor-1" and out.n == 8
    np.testing.assert_array_equal(out.obs, sent.obs.astype(np.float32))
    np.testing.assert_array_equal(out.rewards, sent.rewards.astype(np.float32))


def test_other_runs_keys_are_not_received(router_port: int) -> None:
    received: queue.Queue[str] = queue.Queue()
    other = RunKeys("zt2")
    with open_session(loopback_client_config(router_port)) as a, open_session(loopback_client_config(router_port)) as b:
        a.declare_subscriber(KEYS.everything, lambda s: received.put(str(s.key_expr)))
        pub_other = b.declare_publisher(other.episodes("actor-1"))
        pub_mine = b.declare_publisher(KEYS.episodes("actor-1"))
        wait_matching(pub_mine)
        pub_other.put(b"not for run zt")
        pub_mine.put(b"for run zt")
        assert received.get(timeout=WAIT) == KEYS.episodes("actor-1")  # same publisher session: in order
        time.sleep(0.05)
        assert received.empty()


def test_liveliness_token_appears_and_disappears_when_its_session_closes(router_port: int) -> None:
    events: queue.Queue[tuple[zenoh.SampleKind, str]] = queue.Queue()
    with open_session(loopback_client_config(router_port)) as coordinator:
        # measured: a subscriber with history=True was reliable where liveliness().get() sometimes missed tokens
        coordinator.liveliness().declare_subscriber(
            KEYS.alive_sub(), lambda s: events.put((s.kind, str(s.key_expr))), history=True)
        token_key = KEYS.alive("actor", "actor-7")
        with open_session(loopback_client_config(router_port)) as actor:
            # keep the token: a LivelinessToken the program drops is undeclared at once
            token = actor.liveliness().declare_token(token_key)
            kind, key = events.get(timeout=WAIT)
            assert (kind, key) == (zenoh.SampleKind.PUT, token_key)
            assert KEYS.parse_alive(key) == ("actor", "actor-7")
            time.sleep(0.1)
            assert events.empty()  # still alive
            t0 = time.monotonic()
        kind, key = events.get(timeout=WAIT)  # the actor's session closed
        assert (kind, key) == (zenoh.SampleKind.DELETE, token_key)
        assert time.monotonic() - t0 < 1.0
        del token


def test_dropped_token_is_undeclared(router_port: int) -> None:
    """Measured here: a token must stay referenced for as long as the process lives."""
    events: queue.Queue[str] = queue.Queue()
    with open_session(loopback_client_config(router_port)) as actor, \
            open_session(loopback_client_config(router_port)) as coordinator:
        kept = actor.liveliness().declare_token(KEYS.alive("actor", "kept"))
        actor.liveliness().declare_token(KEYS.alive("actor", "dropped"))  # the result is dropped
        time.sleep(0.1)
        coordinator.liveliness().declare_subscriber(
            KEYS.alive_sub(), lambda s: events.put(str(s.key_expr)), history=True)
        assert events.get(timeout=WAIT) == KEYS.alive("actor", "kept")
        time.sleep(0.2)
        assert events.empty()
        kept.undeclare()


CHILD = """
import sys, time
from common.keys import RunKeys
from common.zenoh_session import loopback_client_config, open_session
with open_session(loopback_client_config(int(sys.argv[1]))) as session:
    token = session.liveliness().declare_token(RunKeys("zt").alive("actor", "frozen"))
    print("ready", flush=True)
    time.sleep(60)
"""


@pytest.mark.skipif(not hasattr(signal, "SIGSTOP"), reason="needs SIGSTOP")
def test_frozen_process_token_goes_within_the_lease(router_port: int) -> None:
    """lease_ms=1000 (the default): a process that stops answering is declared dead in about a second."""
    events: queue.Queue[tuple[float, zenoh.SampleKind]] = queue.Queue()
    root = Path(__file__).resolve().parents[1]
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(router_port)], cwd=root, stdout=subprocess.PIPE,
                             text=True, env={**os.environ, "PYTHONPATH": str(root)})
    try:
        with open_session(loopback_client_config(router_port)) as coordinator:
            coordinator.liveliness().declare_subscriber(
                KEYS.alive("actor", "frozen"), lambda s: events.put((time.monotonic(), s.kind)), history=True)
            assert child.stdout is not None and child.stdout.readline().strip() == "ready"
            assert events.get(timeout=WAIT)[1] == zenoh.SampleKind.PUT
            stopped = time.monotonic()
            child.send_signal(signal.SIGSTOP)  # frozen: the socket stays open, keep-alives stop
            gone, kind = events.get(timeout=WAIT)
            assert kind == zenoh.SampleKind.DELETE
            print(f"frozen process declared dead after {gone - stopped:.2f} s")
            assert gone - stopped < 2.5, gone - stopped  # ~1 s lease (Zenoh's default would be ~10 s)
    finally:
        child.kill()  # SIGKILL works on a stopped process
        child.wait(timeout=WAIT)
        if child.stdout is not None:
            child.stdout.close()


def test_late_subscriber_with_history_sees_existing_tokens(router_port: int) -> None:
    events: queue.Queue[str] = queue.Queue()
    with open_session(loopback_client_config(router_port)) as actor, \
            open_session(loopback_client_config(router_port)) as coordinator:
        token = actor.liveliness().declare_token(KEYS.alive("actor", "a1"))
        time.sleep(0.05)  # the token is declared before the subscriber exists
        coordinator.liveliness().declare_subscriber(
            KEYS.alive_sub("actor"), lambda s: events.put(str(s.key_expr)), history=True)
        assert events.get(timeout=WAIT) == KEYS.alive("actor", "a1")
        token.undeclare()


def test_status_queryable_replies_on_its_own_key(router_port: int) -> None:
    status_key = KEYS.status("learner_protagonist", "lp-1")
    snapshot = Status(run_id=RUN, service="learner_protagonist", process_id="lp-1", time=time.time(),
                      counters={"updates": 3}, dropped={"bad_shape": 1}, info={})

    def answer(query: zenoh.Query) -> None:
        query.reply(status_key, encode(snapshot))  # reply on a concrete key, not the query's wildcard

    with open_session(loopback_client_config(router_port)) as learner, \
            open_session(loopback_client_config(router_port)) as tool:
        learner.declare_queryable(status_key, answer)
        deadline = time.monotonic() + WAIT
        replies: list[Status] = []
        while not replies:  # the queryable's declaration reaches the router asynchronously
            assert time.monotonic() < deadline, "no status reply"
            for reply in tool.get(KEYS.status_sub(), timeout=1.0):
                assert reply.ok is not None
                assert str(reply.ok.key_expr) == status_key
                replies.append(decode_as(reply.ok.payload.to_bytes(), SHAPE, Status))
            if not replies:
                time.sleep(0.01)
    assert replies[0] == snapshot


def test_router_drops_what_exceeds_max_message_bytes(port: int) -> None:
    with open_loopback_router(port, max_message_bytes=64 * 1024), \
            open_session(loopback_client_config(port)) as a, open_session(loopback_client_config(port)) as b:
        sizes: queue.Queue[int] = queue.Queue()
        a.declare_subscriber(KEYS.phase, lambda s: sizes.put(len(s.payload.to_bytes())))
        pub = b.declare_publisher(KEYS.phase)
        wait_matching(pub)
        pub.put(b"x" * 200_000)
        pub.put(b"x" * 1000)
        assert sizes.get(timeout=WAIT) == 1000  # in order from one publisher: the big one never came
