"""Instruments for ``arl/Disentangle-v0`` (issue #14): why does SAC not learn to disentangle at CPU scale?

    .venv/bin/python bench/disentangle_probe.py returns            # eq. (6) returns of 3 reference behaviours
    .venv/bin/python bench/disentangle_probe.py random --episodes 50
    .venv/bin/python bench/disentangle_probe.py noise --trials 40
    .venv/bin/python bench/disentangle_probe.py train configs/disentangle-sac.yaml --out DIR --set k=v ...
    .venv/bin/python bench/disentangle_probe.py summarize DIR [DIR ...]
    .venv/bin/python bench/disentangle_probe.py score DIR [DIR ...]

``returns``: the discounted return under eq. (6) of standing still for the whole horizon, of the planner's
escape from each start, and of a collision at the first step: whether the reward makes the escape worth
taking at all.

``random``: uniform random actions from each training start: steps until the episode ends, how it ends,
the largest S-O distance reached.

``noise``: the planner's escape from each training start with Gaussian noise of standard deviation
``sigma`` added to every action (then clipped to the box): the success rate, i.e. how narrow the way out is
for a stochastic policy.

``train``: ``arl train`` (the serial wiring, unchanged) with the training env wrapped by a recorder that
writes one line per episode into ``DIR/probe.jsonl``: steps, how it ended (collision, success, truncation),
mean ``||a||_2`` and mean ``|a_i|`` of its actions, the largest S-O distance. The serial wiring runs its
evaluation episodes (deterministic, from the test starts) on the training env too: their lines have
``start: explicit``. For ASAC a line covers the whole episode, adversary steps included (``metrics.jsonl``
says which steps were whose). The env's own ``action_cost`` (per radian; ``returns --action-cost X``,
``train --set env.kwargs.action_cost=X``) weighs eq. (6)'s action penalty.

``summarize`` prints the recorder's lines per block of training episodes (evaluation episodes left out).

``score`` gives each run directory (of ``train`` or ``arl train``) the numbers of ``arl reproduce
disentangle``: the success rate of its last 100 protagonist-phase training episodes (``metrics.jsonl``) and
of the trials (:func:`common.arl.reproduce.trials`: 25 stochastic episodes from each test start and each
training start, run and written to ``trials.json`` if missing, in the task's own env), then their mean and
standard error over the directories.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from common.envs.disentangle import Disentangle, load_starts  # noqa: E402

SIGMAS = (0.0, 0.05, 0.1, 0.2, 0.3)


def _escapes() -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """(start q, escape actions) of the training and test starts, from the packaged starts file."""
    data = load_starts().raw
    return {group: [(np.array(s["q"]), np.asarray(s["escape"]["actions"], dtype=np.float64)) for s in data[group]]
            for group in ("train", "test")}


def _run(env: Disentangle, q: np.ndarray, actions: Any) -> dict[str, Any]:
    """Play ``actions`` (an iterable, or a callable of the step index) from ``q`` until the episode ends."""
    env.reset(options={"start": q})
    ret, disc, steps, dmax, norms = 0.0, 1.0, 0, 0.0, []
    info: dict[str, Any] = {"success": False, "collision": False}
    trunc = False
    t = 0
    while True:
        a = actions(t) if callable(actions) else (actions[t] if t < len(actions) else np.zeros(7))
        _, r, term, trunc, info = env.step(a)
        norms.append(float(np.linalg.norm(np.clip(a, -1, 1))))
        ret += disc * r
        disc *= env.config.gamma
        steps += 1
        dmax = max(dmax, info["distance"])
        t += 1
        if term or trunc:
            break
    end = "success" if info["success"] else "collision" if info["collision"] else "truncation"
    return {"steps": steps, "end": end, "return": ret, "max_distance": dmax, "mean_norm": float(np.mean(norms))}


def cmd_returns(args: argparse.Namespace) -> None:
    env = Disentangle() if args.action_cost is None else Disentangle(action_cost=args.action_cost)
    gamma, horizon = env.config.gamma, env.config.horizon
    per_unit = env.config.action_cost * env.config.max_joint_step
    print(f"eq. (6), gamma {gamma}, horizon {horizon}, action cost {env.config.action_cost} per rad; "
          f"discounted return from t = 0")
    print(f"  stand still (a = 0) for the horizon:        {0.0:8.2f}")
    print(f"  collide at the first step:                  {-(1 - gamma ** (horizon + 1)) / (1 - gamma):8.2f}")
    print(f"  keep |a_i| = 1 on all joints for the horizon: "
          f"{-per_unit * np.sqrt(7) * (1 - gamma ** horizon) / (1 - gamma):8.2f}")
    for group, items in _escapes().items():
        for k, (q, acts) in enumerate(items):
            r = _run(env, q, list(acts))
            print(f"  escape {group}/{k}: {r['steps']:3d} steps, {r['end']:10s} mean ||a|| {r['mean_norm']:.2f}, "
                  f"return {r['return']:8.2f}")
    env.close()


def cmd_random(args: argparse.Namespace) -> None:
    env = Disentangle()
    rng = np.random.default_rng(args.seed)
    print(f"uniform random actions in [-1, 1]^7, {args.episodes} episodes from each training start (seed {args.seed})")
    rows = []
    for k, (q, _) in enumerate(_escapes()["train"]):
        rs = [_run(env, q, lambda t: rng.uniform(-1, 1, 7)) for _ in range(args.episodes)]
        rows += rs
        _print_block(f"train/{k}", rs)
    _print_block("all", rows)
    env.close()


def _print_block(name: str, rs: list[dict[str, Any]]) -> None:
    steps = np.array([r["steps"] for r in rs])
    ends = {e: sum(r["end"] == e for r in rs) / len(rs) for e in ("collision", "success", "truncation")}
    dmax = np.array([r["max_distance"] for r in rs])
    print(f"  {name:8s} steps mean {steps.mean():5.1f} median {np.median(steps):4.0f} max {steps.max():3d}; "
          f"collision {ends['collision']:.2f} success {ends['success']:.2f} truncation {ends['truncation']:.2f}; "
          f"max distance mean {dmax.mean():.3f} max {dmax.max():.3f} m")


def cmd_noise(args: argparse.Namespace) -> None:
    env = Disentangle()
    rng = np.random.default_rng(args.seed)
    group = "test" if args.test else "train"
    print(f"planner escapes of the {group} starts + N(0, sigma^2) per action component, {args.trials} trials a "
          f"start (seed {args.seed}); after the escape's last action the noise alone continues (a = noise)")
    for sigma in args.sigmas:
        per = []
        steps = []
        for q, acts in _escapes()[group]:
            ok = 0
            for _ in range(args.trials):
                noise = rng.normal(0.0, sigma, size=(env.config.horizon, 7))
                r = _run(env, q, lambda t, acts=acts, noise=noise: (acts[t] if t < len(acts) else 0.0) + noise[t])
                ok += r["end"] == "success"
                steps.append(r["steps"])
            per.append(ok / args.trials)
        print(f"  sigma {sigma:4.2f}: success {np.mean(per):.3f}  per start {[round(x, 3) for x in per]}  "
              f"steps mean {np.mean(steps):.1f}")
    env.close()


class Recorder(gym.Wrapper):
    """Writes one JSON line per finished episode (see the module docstring)."""

    def __init__(self, env: gym.Env, path: Path) -> None:
        super().__init__(env)
        self.file = path.open("w")
        self.episode = 0
        self._clear()

    def _clear(self) -> None:
        self.steps, self.norms, self.abs, self.dmax, self.start = 0, [], [], 0.0, None

    def reset(self, **kwargs: Any) -> Any:
        obs, info = self.env.reset(**kwargs)
        if info.get("start") == "current":  # ASAC's hand-over: the clock restarts, the episode goes on
            return obs, info
        if self.steps:  # an episode cut short by a reset (not expected; recorded as such)
            self._write("reset")
        self._clear()
        self.start = info.get("start")
        self.dmax = float(info.get("distance", 0.0))
        return obs, info

    def step(self, action: Any) -> Any:
        obs, r, term, trunc, info = self.env.step(action)
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1, 1)
        self.steps += 1
        self.norms.append(float(np.linalg.norm(a)))
        self.abs.append(float(np.abs(a).mean()))
        self.dmax = max(self.dmax, float(info["distance"]))
        if term or trunc:
            self._write("success" if info["success"] else "collision" if info["collision"] else "truncation")
            self._clear()
        return obs, r, term, trunc, info

    def _write(self, end: str) -> None:
        self.episode += 1
        self.file.write(json.dumps({"episode": self.episode, "start": self.start, "steps": self.steps, "end": end,
                                    "mean_norm": round(float(np.mean(self.norms)), 4),
                                    "mean_abs": round(float(np.mean(self.abs)), 4),
                                    "max_distance": round(self.dmax, 4)}) + "\n")
        self.file.flush()


def cmd_train(args: argparse.Namespace) -> None:
    import common.arl.runner as runner

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    made = runner.make_env
    calls = {"n": 0}

    def make_recorded(cfg: Any, render_mode: str | None = None) -> gym.Env:
        env = made(cfg, render_mode=render_mode)
        calls["n"] += 1
        if calls["n"] > 1:
            return env  # the first is the training env
        return Recorder(env, out / "probe.jsonl")

    runner.make_env = make_recorded
    summary = runner.train_from_file(args.config, out=out, overrides=args.set, quiet=args.quiet)
    print(json.dumps({k: v for k, v in summary.items() if k != "figures"}))


def _merge_handovers(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Lines a recorder wrote before it knew ASAC's hand-over (``reset(start="current")``): an adversary part
    (ended ``reset``) and the protagonist's part, joined back into one episode."""
    out: list[dict[str, Any]] = []
    for r in rows:
        if out and out[-1]["end"] == "reset" and r["start"] == "current":
            a = out.pop()
            n = a["steps"] + r["steps"]
            r = {**r, "start": a["start"], "steps": n, "max_distance": max(a["max_distance"], r["max_distance"]),
                 **{k: (a[k] * a["steps"] + r[k] * r["steps"]) / n for k in ("mean_norm", "mean_abs")}}
        out.append(r)
    return out


def cmd_summarize(args: argparse.Namespace) -> None:
    for d in args.dirs:
        rows = [json.loads(line) for line in (Path(d) / "probe.jsonl").read_text().splitlines() if line.strip()]
        rows = _merge_handovers(rows)
        evaluation = [r for r in rows if r["start"] == "explicit"]
        rows = [r for r in rows if r["start"] != "explicit"]
        print(f"{d}: {len(rows)} training episodes ({len(evaluation)} evaluation episodes, from the test starts, "
              f"left out: {sum(r['end'] == 'success' for r in evaluation)} successes)")
        print("  episodes     steps  collision success trunc  mean||a||  mean|a_i|  max dist (mean/max)")
        for lo in range(0, len(rows), args.block):
            b = rows[lo:lo + args.block]
            ends = {e: np.mean([r["end"] == e for r in b]) for e in ("collision", "success", "truncation")}
            print(f"  {lo + 1:5d}-{lo + len(b):<5d} {np.mean([r['steps'] for r in b]):6.1f}  {ends['collision']:9.2f} "
                  f"{ends['success']:7.2f} {ends['truncation']:5.2f}  {np.mean([r['mean_norm'] for r in b]):9.3f}  "
                  f"{np.mean([r['mean_abs'] for r in b]):9.3f}  {np.mean([r['max_distance'] for r in b]):.3f}/"
                  f"{np.max([r['max_distance'] for r in b]):.3f}")


def score(run_dir: Path) -> tuple[float, float, float]:
    """(training success of the last 100 protagonist-phase episodes, test-trial success, train-trial success)."""
    from common.arl.reproduce import trials

    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    episodes = [r for r in rows if r.get("kind") == "episode" and r.get("phase") == "protagonist"]
    train = float(np.mean([bool(r["success"]) for r in episodes[-100:]]))
    path = run_dir / "trials.json"
    t = json.loads(path.read_text()) if path.is_file() else trials(run_dir)
    return (train, float(np.mean([s["success_rate"] for s in t["test"]])),
            float(np.mean([s["success_rate"] for s in t["train"]])))


def cmd_score(args: argparse.Namespace) -> None:
    got = []
    for d in args.dirs:
        got.append(score(Path(d)))
        print(f"  {d}: training (last 100) {got[-1][0]:.3f}  test trials {got[-1][1]:.3f}  "
              f"train-start trials {got[-1][2]:.3f}")
    arr = np.array(got)
    se = arr.std(axis=0, ddof=1) / np.sqrt(len(arr)) if len(arr) > 1 else np.zeros(3)
    print(f"  mean over {len(arr)}: training {arr[:, 0].mean():.3f} ± {se[0]:.3f}  test {arr[:, 1].mean():.3f} ± "
          f"{se[1]:.3f}  train-start trials {arr[:, 2].mean():.3f} ± {se[2]:.3f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("returns")
    p.add_argument("--action-cost", type=float, default=None,
                   help="the env's action_cost (per radian of joint travel; 50 is the old [-1, 1]^7 unit)")
    p = sub.add_parser("random")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("noise")
    p.add_argument("--trials", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sigmas", type=float, nargs="+", default=list(SIGMAS))
    p.add_argument("--test", action="store_true", help="the test starts' escapes (for comparison only)")
    p = sub.add_parser("train")
    p.add_argument("config")
    p.add_argument("--out", required=True)
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--quiet", action="store_true")
    p = sub.add_parser("summarize")
    p.add_argument("dirs", nargs="+")
    p.add_argument("--block", type=int, default=100)
    p = sub.add_parser("score")
    p.add_argument("dirs", nargs="+")
    args = parser.parse_args(argv)
    {"returns": cmd_returns, "random": cmd_random, "noise": cmd_noise, "train": cmd_train,
     "summarize": cmd_summarize, "score": cmd_score}[args.cmd](args)


if __name__ == "__main__":
    main()
