"""Shared fixtures: free ports and a Zenoh router on loopback (multicast off, closed after the test).

Every Zenoh session a test opens must be closed (``with`` or ``finally``): each callback subscriber
runs on a non-daemon thread, so a session left open makes the test process hang at exit.
"""

from __future__ import annotations

import socket
from collections.abc import Iterator
from typing import NamedTuple

import pytest
import zenoh

from common.zenoh_session import open_loopback_router


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picks it; a race is unlikely)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LoopbackRouter(NamedTuple):
    port: int
    session: zenoh.Session


@pytest.fixture
def port() -> int:
    """A free TCP port on 127.0.0.1."""
    return free_port()


@pytest.fixture
def loopback_router() -> Iterator[LoopbackRouter]:
    """A Zenoh router session listening on 127.0.0.1 only, open for the test and closed after it."""
    port = free_port()
    session = open_loopback_router(port)
    try:
        yield LoopbackRouter(port, session)
    finally:
        session.close()


@pytest.fixture
def router_port(loopback_router: LoopbackRouter) -> int:
    """The port of :func:`loopback_router` (for tests that only connect clients to it)."""
    return loopback_router.port
