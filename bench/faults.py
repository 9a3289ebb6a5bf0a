"""Recovery from faults, measured in real ``arl run`` runs (issue #10 item 7; not a test):
``python bench/faults.py`` (every fault, ``--repeats 3``), ``--only FAULT``, ``--repeats N``.

Each repeat is a fresh secure ``arl run`` of ``configs/smoke.yaml`` (4 iterations of 10 + 10 episodes,
``service.max_lag_steps=48``, a checkpoint set every 60 updates: what ``tests/test_faults.py`` runs), with
one fault once the run is under way:

- ``actor``: SIGKILL of ``actor-1`` once it has taken 20 steps;
- ``learner``: SIGKILL of the protagonist learner once it has a checkpoint set and 40 more transitions;
- ``coordinator``: SIGKILL of the coordinator in the middle of a phase (iteration 1 or later, some
  episodes of the phase counted, tickets out);
- ``router``: SIGKILL of the router once 10 episodes are counted, started again (same command line) 1 s
  later (``arl run`` does not supervise its router; compose's ``restart: on-failure`` does);
- ``checkpoint``: SIGKILL of the protagonist learner while it writes a checkpoint set (its ``.partial``
  directory exists), once it has ingested 200 transitions.

``arl run`` restarts the killed service (``service.max_restarts``). Measured per repeat:

- **survived**: the run exits 0 with exact counts per phase, no episode counted twice (an episode
  received but not counted, its ticket voided by a flap and run again by another actor, is shown apart);
- **recovery time**: from the SIGKILL to the first episode the coordinator counts (its ``metrics.jsonl``
  line) after the killed process is back: a new process of that service answers a status query (for
  the router: a status query through the new router is answered). It includes the restart (a fresh
  Python process importing torch, about 2 to 5 s here) and the resume;
- **data lost**: transitions missing from the learners' final replays: seq holes (batches a learner never
  got: ``seq_gaps``) and, when no actor was killed (a SIGKILLed actor's log has no final count), the
  transitions the actors say they sent minus the replays' rows; duplicates (a row twice) are counted too.

The table goes into docs/reliability.md. Every loop is bounded; processes are stopped by PID only.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.hostile import counts_exact  # noqa: E402
from common.checkpoint_set import latest_set  # noqa: E402
from common.keys import RunKeys  # noqa: E402
from common.messages import Status  # noqa: E402
from common.sac.arrays import load_npz  # noqa: E402
from common.service_config import load_service_config  # noqa: E402
from common.zenoh_session import open_session  # noqa: E402
from services.launch import query_status  # noqa: E402

SMOKE = ROOT / "configs" / "smoke.yaml"
RUN_ARGS = ["arl.iterations=4", "arl.adversary_episodes=10", "arl.protagonist_episodes=10",
            "service.max_lag_steps=48", "service.checkpoint_every_updates=60"]
RUN_TIMEOUT_S = 240
FAULTS = ("actor", "learner", "coordinator", "router", "checkpoint")


@dataclass
class Repeat:
    fault: str
    survived: bool = False
    recovery_s: float | None = None
    lost_transitions: int | None = None
    seq_gaps: int = 0
    duplicates: int = 0
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


def _pids_of(port: int, module: str) -> list[int]:
    needle = f"tcp/127.0.0.1:{port}"
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        with contextlib.suppress(OSError):
            cmd = (Path("/proc") / pid / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            if needle in cmd and module in cmd:
                found.append(int(pid))
    return found


def _ready(fault: str, out: Path) -> tuple[str, Callable[[Status], bool]]:
    """The service to kill and when."""
    if fault == "actor":
        return "actor", lambda st: st.process_id == "actor-1" and st.counters["steps"] > 20
    if fault == "learner":
        ckpt = out / "checkpoints" / "protagonist"

        def learner(st: Status) -> bool:
            found = latest_set(ckpt)
            return (found is not None and st.counters["ingested"] > found.meta.get("ingested", 0) + 40
                    and st.counters["ingested"] > 200)
        return "learner_protagonist", learner
    if fault == "coordinator":
        return "coordinator", lambda st: (st.counters["iteration"] >= 1 and st.counters["tickets_out"] > 0
                                          and 0 < st.counters["episodes_in_phase"] < st.counters["quota"])
    if fault == "router":
        return "coordinator", lambda st: st.counters["episodes_counted"] >= 10
    sets = out / "checkpoints" / "protagonist" / "sets"

    def writing(st: Status) -> bool:
        return st.counters["ingested"] > 200 and sets.is_dir() and any(sets.glob(".*.partial"))
    return "learner_protagonist", writing


def one(fault: str, out: Path) -> Repeat:
    rep = Repeat(fault)
    args = [sys.executable, "-m", "common.cli", "run", str(SMOKE), "--out", str(out), "--quiet"]
    for item in RUN_ARGS:
        args += ["--set", item]
    launcher = subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    router: subprocess.Popen[bytes] | None = None
    try:
        deadline = time.monotonic() + 90
        while not (out / "config.yaml").is_file() and time.monotonic() < deadline:
            time.sleep(0.05)
        cfg = yaml.safe_load((out / "config.yaml").read_text())
        keys, port = RunKeys(cfg["service"]["run_id"]), cfg["service"]["router_port"]
        service, ready = _ready(fault, out)
        observer = load_service_config(out / "config.yaml").service.zenoh_client(None, "observer")
        t_kill = t_back = None
        with open_session(observer) as session:
            killed_pid = None
            while killed_pid is None and time.monotonic() < deadline:
                for st in query_status(session, keys, service, timeout_s=0.5):
                    if killed_pid is None and ready(st):
                        if fault == "router":
                            (killed_pid,) = _pids_of(port, "services.router")
                            argv = (Path("/proc") / str(killed_pid) / "cmdline").read_bytes().split(b"\0")[:-1]
                        else:
                            killed_pid = int(st.info["pid"])
                        os.kill(killed_pid, signal.SIGKILL)
                        t_kill = time.time()
                        if fault == "checkpoint":  # the write was still under way when it died
                            sets = out / "checkpoints" / "protagonist" / "sets"
                            rep.extra["mid_write"] = any(sets.glob(".*.partial"))
                        rep.extra["killed"] = st.process_id if fault != "router" else "router"
                time.sleep(0.002 if fault == "checkpoint" else 0.02)
            if killed_pid is None:
                rep.note = f"no {service} process got ready"
                return rep
            if fault == "router":
                time.sleep(1.0)
                router = subprocess.Popen([a.decode() for a in argv], cwd=ROOT, env=_env(),
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            back_deadline = time.monotonic() + 60
            who = "coordinator" if fault == "router" else service
            while t_back is None and time.monotonic() < back_deadline and launcher.poll() is None:
                for st in query_status(session, keys, who, timeout_s=0.5):
                    # the router: anything answered through the new one; else a new process of the service
                    if fault == "router" or (st.process_id == rep.extra["killed"]
                                             and int(st.info["pid"]) != killed_pid):
                        t_back = time.time()
                time.sleep(0.02)
        launcher.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            launcher.wait(timeout=30)
        if router is not None:
            router.terminate()
            router.wait(timeout=30)
    wrong = (counts_exact(out, uncounted=True) if launcher.returncode == 0
             else f"arl run exited with {launcher.returncode}")
    if wrong is None:
        rep.extra["uncounted"] = json.loads((out / "summary.json").read_text())["episodes"]["uncounted"]
    rep.survived = wrong is None
    rep.note = wrong or ""
    if t_back is not None:
        after = [m["time"] for m in _metrics(out) if m["kind"] == "episode" and m["counted"] and m["time"] > t_back]
        rep.recovery_s = min(after) - t_kill if after and t_kill is not None else None
    rep.extra["back_s"] = None if t_back is None or t_kill is None else t_back - t_kill
    rows_total = 0
    for role in ("protagonist", "adversary"):
        found = latest_set(out / "checkpoints" / role)
        if found is None:
            rep.note += f" no checkpoint set of {role}"
            return rep
        counters = json.loads(found.file("learner.json").read_text())["counters"]
        replay = load_npz(found.file("replay.npz"))
        rows = np.concatenate([replay["obs"], replay["actions"], replay["next_obs"]], axis=1)
        rep.duplicates += len(rows) - len(np.unique(rows, axis=0))
        rep.seq_gaps += int(counters["seq_gaps"])
        rows_total += len(rows)
    sent = _sent(out)
    rep.lost_transitions = None if fault == "actor" or sent is None else sent - rows_total
    rep.extra["restarts"] = ((out / "restarts.jsonl").read_text().count("\n")
                             if (out / "restarts.jsonl").is_file() else 0)
    return rep


def _metrics(out: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def _sent(out: Path) -> int | None:
    total = 0
    for log in (out / "logs").glob("actor-*.log"):
        found = re.findall(r"(\d+) transitions sent", log.read_text())
        if not found:
            return None
        total += int(found[-1])
    return total


def _fmt(xs: list[float]) -> str:
    return f"{statistics.median(xs):.1f} s, {max(xs):.1f} s" if xs else "-"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--only", action="append", choices=FAULTS, default=None)
    args = p.parse_args(argv)
    faults = args.only or list(FAULTS)
    print(f"faults: {args.repeats} repeats of {', '.join(faults)}; python {platform.python_version()}, "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}, "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    results: dict[str, list[Repeat]] = {}
    for fault in faults:
        for i in range(args.repeats):
            with tempfile.TemporaryDirectory(prefix=f"arl-fault-{fault}-") as tmp:
                t0 = time.monotonic()
                r = one(fault, Path(tmp))
                results.setdefault(fault, []).append(r)
                print(f"  {fault} #{i + 1}: survived {r.survived}, recovery {r.recovery_s}, back after "
                      f"{r.extra.get('back_s')}, lost transitions {r.lost_transitions}, seq gaps {r.seq_gaps}, "
                      f"duplicates {r.duplicates}, restarts {r.extra.get('restarts')}, "
                      f"uncounted {r.extra.get('uncounted')}, mid-write {r.extra.get('mid_write')} "
                      f"({time.monotonic() - t0:.0f} s) "
                      f"{r.note}", flush=True)
    print("\n| fault | survived | recovery time (median, max) | data lost |")
    print("|---|---|---|---|")
    bad = 0
    for fault, reps in results.items():
        ok = sum(r.survived for r in reps)
        times = [r.recovery_s for r in reps if r.recovery_s is not None]
        lost = [r.lost_transitions for r in reps if r.lost_transitions is not None]
        gaps, dups = sum(r.seq_gaps for r in reps), sum(r.duplicates for r in reps)
        lost_text = (f"{sum(lost)} transitions" if lost else "n/a (a killed actor logs no count)") + \
            f", {gaps} seq holes, {dups} duplicates"
        bad += (len(reps) - ok) + gaps + dups + sum(lost)
        print(f"| {fault} | {ok}/{len(reps)} | {_fmt(times)} | {lost_text} |")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
