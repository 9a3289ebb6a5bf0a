"""Robot figures (not a test): ``python bench/robot.py [--seconds 10] [--repeats 3]`` (docs/robot.md section 6).

Real processes on 127.0.0.1: a secure router and the simulated robot (``services.robot_sim``, 50 Hz), the
hardware env of an actor in this process. Prints:

1. control-period jitter: the driver's own tick intervals and lateness (p50/p99) over ``--seconds`` while
   a hardware env steps a uniform random policy against it, and the commands the safety layer clamped;
2. stop latency on link loss: the router is SIGKILLed mid-episode; from the driver's log, the time from
   the last command applied to the watchdog's hold, and from the hold to the arm at rest (``--repeats``);
3. stop latency on e-stop: an e-stop put by another session; from the driver's log, put -> applied, and
   hold -> at rest (``--repeats``);
4. commands clamped per 1,000 steps of a uniform random policy, by the safety layer alone (kinematic
   model, no driver), over 10,000 steps from the training starts: in episodes of the task's 100 steps,
   and as one 10,000-step random walk (which reaches the limits and the box).
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.envs.disentangle import load_starts  # noqa: E402
from common.kinematics import ArmKinematics  # noqa: E402
from common.robot_protocol import EStop, encode_robot  # noqa: E402
from common.safety import SafetyLayer  # noqa: E402
from common.service_config import RobotConfig  # noqa: E402
from services.launch import query_status  # noqa: E402
from services.robot_sim.rig import Rig, hardware_env  # noqa: E402


def _pct(values: list[float]) -> str:
    a = np.array(values)
    return f"p50 {np.percentile(a, 50):.1f} ms, p99 {np.percentile(a, 99):.1f} ms, max {a.max():.1f} ms (n={len(a)})"


def jitter(seconds: float) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        rig = Rig(Path(tmp), auto_confirm_s=0.05, stale_state_s=0.3)
        session = rig.session("hardware_actor")
        observer = rig.session("observer")
        try:
            env = hardware_env(rig, session, threading.Event(), [])
            rng = np.random.default_rng(0)
            steps = 0
            t_end = time.monotonic() + seconds
            env.reset(seed=0)
            while time.monotonic() < t_end:
                _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 7))
                steps += 1
                if term or trunc:
                    env.reset(seed=steps)
            st = query_status(observer, rig.keys, "robot")[0].counters
            print(f"1. control period at 50 Hz over {seconds:.0f} s with a random policy stepping: interval "
                  f"p50 {st['period_p50_ms']:.2f} ms, p99 {st['period_p99_ms']:.2f} ms; lateness p50 "
                  f"{st['late_p50_ms']:.2f} ms, p99 {st['late_p99_ms']:.2f} ms; overruns {st['overruns']:.0f} of "
                  f"{st['timed_periods']:.0f} periods")
            print(f"   hardware env: {steps} steps, safety {dict(env.safety.counts)} of {env.safety.commands} "
                  f"commands, stops {dict(env.stops)}")
        finally:
            observer.close()
            session.close()
            rig.close()


def link_loss(repeats: int) -> None:
    gaps, rests = [], []
    for k in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            rig = Rig(Path(tmp), auto_confirm_s=0.05, stale_state_s=0.3)
            session = rig.session("hardware_actor")
            try:
                env = hardware_env(rig, session, threading.Event(), [])
                env.reset(seed=k)
                for _ in range(3):
                    env.step(np.zeros(7))
                time.sleep(0.1)
                n_before = len(re.findall("watchdog: hold", rig.log()))
                env.step(np.full(7, 0.5))
                rig.router.send_signal(signal.SIGKILL)
                rig.router.wait(timeout=10)
                env.step(np.full(7, 0.5))
                time.sleep(0.5)
                holds = re.findall(r"watchdog: hold at [\d.]+: no valid command for ([\d.]+) ms", rig.log())[n_before:]
                rest = re.findall(r"at rest at [\d.]+, ([\d.]+) ms after the hold", rig.log())
                gaps.append(float(holds[0]))
                rests.append(float(rest[-1]))
            finally:
                session.close()
                rig.close()
    print(f"2. link loss (router SIGKILLed): last command -> hold {_pct(gaps)}; hold -> at rest {_pct(rests)}")


def estop(repeats: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        rig = Rig(Path(tmp), auto_confirm_s=0.05, stale_state_s=0.3)
        session = rig.session("hardware_actor")
        other = rig.session("observer")
        operator = rig.session("operator")
        try:
            env = hardware_env(rig, session, threading.Event(), [])
            for k in range(repeats):
                env.reset(seed=k)
                for _ in range(2):
                    env.step(np.full(7, 0.3))
                other.put(rig.keys.estop_engage, encode_robot(EStop(source="bench", time=time.time(), engaged=True,
                                                                    reason=f"bench {k}")))
                env.step(np.full(7, 0.3))
                time.sleep(0.3)
                operator.put(rig.keys.estop_release, encode_robot(EStop(source="bench", time=time.time(),
                                                                        engaged=False, reason="bench")))
                time.sleep(0.3)
            engaged = r"e-stop engaged at [\d.]+ by bench \(sent [\d.]+, ([\d.]+) ms"
            applied = [float(x) for x in re.findall(engaged, rig.log())]
            rest = [float(x) for x in re.findall(r"at rest at [\d.]+, ([\d.]+) ms after the hold", rig.log())]
            print(f"3. e-stop: put -> applied by the driver {_pct(applied)}; hold -> at rest {_pct(rest)}")
        finally:
            operator.close()
            other.close()
            session.close()
            rig.close()


def clamped_offline(steps: int = 10_000) -> None:
    kin = ArmKinematics()
    try:
        starts = load_starts().train
        for episode in (100, steps):
            safety = SafetyLayer(RobotConfig(), kin)
            rng = np.random.default_rng(0)
            measured = previous = np.zeros(7)
            for i in range(steps):
                if i % episode == 0:
                    measured = np.array(starts[(i // episode) % len(starts)])
                    previous = safety.start_target(measured)
                f = safety.filter(previous + rng.uniform(-1, 1, 7) * 0.02, previous, measured)
                previous = measured = f.target
            per = {k: round(v * 1000 / steps, 1) for k, v in safety.counts.items()}
            print(f"4. safety layer alone, uniform random policy, {steps} steps in episodes of {episode} from the "
                  f"training starts (no collisions): clamped or refused per 1,000 steps: {per or 'none'}")
    finally:
        kin.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    os.chdir(ROOT)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    jitter(args.seconds)
    link_loss(args.repeats)
    estop(args.repeats)
    clamped_offline()
    print(f"load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
