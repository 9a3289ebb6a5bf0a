"""``arl estop RUN``: engage the run's emergency stop from any terminal; ``--release``: the operator releases it.

Engaging needs any principal of the run (``observer`` by default: every role may engage); releasing
needs the ``operator``'s credentials (docs/robot.md). The e-stop is put a few times over half a second
(a lost sample must not leave a robot moving), then every robot driver's status is read back and printed.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from common.keys import RunKeys
from common.robot_protocol import EStop, encode_robot
from common.service_config import load_service_config
from common.zenoh_session import open_session
from services.launch import query_status

REPEATS = 5


def estop(target: str | Path, release: bool = False, reason: str = "", connect: list[str] | None = None,
          overrides: list[str] | tuple[str, ...] = (), credentials: str | None = None) -> int:
    """Engage (or release) the e-stop of the run in ``target`` (its run dir or config); 0 when every robot
    that answered is in the asked state (estop / not estop), 1 otherwise (none answered included)."""
    path = Path(target)
    cfg = load_service_config(path / "config.yaml" if path.is_dir() else path, overrides)
    if credentials is not None:
        cfg.service.credentials = credentials
    keys = RunKeys(cfg.service.run_id)
    zc = cfg.service.zenoh_client(connect, "operator" if release else "observer")
    zc.connect_timeout_ms = 2000
    source = f"arl-estop-{os.uname().nodename.split('.')[0]}-{os.getpid()}"[:64]
    msg = EStop(source=source, time=time.time(), engaged=not release,
                reason=reason or ("released by the operator" if release else "engaged from a terminal"))
    with open_session(zc) as session:
        pub = session.declare_publisher(keys.estop_release if release else keys.estop_engage)
        for _ in range(REPEATS):
            pub.put(encode_robot(EStop(source=msg.source, time=time.time(), engaged=msg.engaged, reason=msg.reason)))
            time.sleep(0.1)
        time.sleep(0.2)
        robots = query_status(session, keys, "robot")
    if not robots:
        where = keys.estop_release if release else keys.estop_engage
        print(f"arl estop: {'released' if release else 'engaged'} on {where}; no robot driver answered")
        return 1
    ok = True
    for st in sorted(robots, key=lambda s: s.process_id):
        state = st.info.get("state")
        ok &= (state == "estop") != release
        print(f"robot {st.process_id}: {state} ({st.info.get('reason')})")
    return 0 if ok else 1
