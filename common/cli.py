"""The ``arl`` command: one subcommand per job; each lives in its own module and is imported lazily."""

from __future__ import annotations

import argparse
import sys


def _train(args: argparse.Namespace) -> int:
    from common.arl.runner import train_from_file

    train_from_file(args.config, out=args.out, seed=args.seed, overrides=args.set, quiet=args.quiet)
    return 0


def _report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from common.arl.report import run_figures, set_curves

    target = Path(args.path)
    if not target.is_dir():
        raise FileNotFoundError(f"{target}: not a run directory or a set of runs")
    if (target / "reproduce.json").exists():  # a set of arl reproduce: its report.md and figures
        from common.arl.report import set_report

        print(set_report(target))
        return 0
    if (target / "config.yaml").exists():
        written = [str(target / name) for name in run_figures(target)]
    else:
        written = [str(target / sub.name / name) for sub in sorted(target.iterdir())
                   if (sub / "config.yaml").exists() for name in run_figures(sub)]
        curves = set_curves(target)
        written += [curves] if curves else []
    if not written:
        raise FileNotFoundError(f"{target}: no evaluations found (metrics.jsonl / evaluations.json)")
    print("\n".join(written))
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from common.arl.reproduce import reproduce

    return reproduce(args.table, out=args.out or f"runs/reproduce-{args.table}", seeds=args.seeds,
                     episodes=args.episodes, jobs=args.jobs, train=args.train, layouts=args.layout,
                     methods=args.methods, extra=args.set, quiet=args.quiet)


def _demo(args: argparse.Namespace) -> int:
    from common.demo import demo

    demo(out=args.out, episodes=args.episodes)
    return 0


def _run(args: argparse.Namespace) -> int:
    from services.launch import run

    return run(args.config, overrides=args.set, out=args.out, quiet=args.quiet)


def _status(args: argparse.Namespace) -> int:
    from services.launch import status

    return status(args.run, connect=args.connect, as_json=args.json, overrides=args.set,
                  credentials=args.credentials)


def _estop(args: argparse.Namespace) -> int:
    from services.estop import estop

    return estop(args.run, release=args.release, reason=args.reason, connect=args.connect, overrides=args.set,
                 credentials=args.credentials)


def _operator(args: argparse.Namespace) -> int:
    from services.operator import main

    return main(args.run, connect=args.connect, overrides=args.set, credentials=args.credentials)


def _credentials(args: argparse.Namespace) -> int:
    from common.credentials import make_credentials

    out = make_credentials(args.folder, args.owner, args.actors, args.hardware_actors)
    own = [*args.actors, *args.hardware_actors]
    print(f"arl credentials: one password per role{', and per actor ' + ', '.join(own) if own else ''} in {out} "
          f"(files 0600); give every process --set service.credentials={out}")
    return 0


def _actor_id(text: str) -> str:
    from common.keys import is_valid_id

    if not is_valid_id(text):
        raise argparse.ArgumentTypeError(f"{text!r} is not an id (1-64 characters of [A-Za-z0-9._-])")
    return text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="arl", description="Adversarial Reinforcement Learning (ARL) for robot policies.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("train", help="train one run of Algorithm 1 in a single process (the reference runner)")
    p.add_argument("config", help="a YAML run config, e.g. configs/maze.yaml")
    p.add_argument("--out", default=None, help="run directory (default: runs/<config name>-seed<seed>)")
    p.add_argument("--seed", type=int, default=None, help="override the config's seed")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value by dotted key, e.g. --set arl.iterations=5 (repeatable)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_train)

    p = sub.add_parser("run", help="run the distributed service on this machine: router, learners, coordinator, actors")
    p.add_argument("config", help="a YAML run config with a service section, e.g. configs/smoke.yaml")
    p.add_argument("--out", default=None, help="run directory (default: runs/<service.run_id>)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value by dotted key, e.g. --set service.actors=3 (repeatable)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_run)

    p = sub.add_parser("status", help="print the status of every process of a running run")
    _running_run_args(p, "arl status logs in as the read-only observer")
    p.add_argument("--json", action="store_true", help="one JSON object per process")
    p.set_defaults(func=_status)

    p = sub.add_parser("estop", help="engage the emergency stop of a run's robots (latched), or release it")
    _running_run_args(p, "a release needs the operator's")
    p.add_argument("--release", action="store_true", help="release a latched e-stop (needs the operator's credentials)")
    p.add_argument("--reason", default="", help="why (shown in every driver's status and log)")
    p.set_defaults(func=_estop)

    p = sub.add_parser("operator", help="the robot operator's terminal: robot states, resets to confirm")
    _running_run_args(p, "it logs in as the operator")
    p.set_defaults(func=_operator)

    p = sub.add_parser("credentials", help="make a folder of fresh Zenoh credentials (one per role) for a run")
    p.add_argument("folder", help="where the files go (made 0700; files 0600)")
    p.add_argument("--owner", type=int, default=None, metavar="UID",
                   help="give the files to this uid (needs root; e.g. 10001, the images' user)")
    p.add_argument("--actors", nargs="+", default=[], metavar="ID", type=_actor_id,
                   help="also a principal of its own for each of these actor ids (it may publish only under "
                        "its id; the actor started with --id ID uses it)")
    p.add_argument("--hardware-actors", nargs="+", default=[], metavar="ID", type=_actor_id,
                   help="the same for hardware actors (--robot)")
    p.set_defaults(func=_credentials)

    p = sub.add_parser("report", help="draw the figures of a run, or of a set of runs, from their saved files")
    p.add_argument("path", help="a run directory (with config.yaml), a set of arl reproduce (report.md and its "
                                "figures), or a directory of METHOD-seedN runs")
    p.set_defaults(func=_report)

    p = sub.add_parser("reproduce", help="run every method x seed of one of the paper's tables and write its report")
    p.add_argument("table", choices=["maze", "disentangle"],
                   help="maze: Table III (SAC, RA, RA-hold, ASAC10/100/1000, default and paper adversary) on each "
                        "layout; disentangle: SAC vs ASAC10 with H_A = 1, 5, 10 at a CPU budget")
    from common.arl.reproduce import DISENTANGLE_BUDGET, DISENTANGLE_SEEDS, MAZE_EPISODES

    p.add_argument("--seeds", type=int, nargs="+", default=None,
                   help=f"seeds (default: 0-4 maze, {' '.join(map(str, DISENTANGLE_SEEDS))} disentangle)")
    p.add_argument("--episodes", type=int, default=None,
                   help=f"episodes per run, the same for every method (default: {MAZE_EPISODES} maze, "
                        f"{int(DISENTANGLE_BUDGET['episodes'])} disentangle)")
    p.add_argument("--jobs", type=int, default=1, help="runs at once, each in its own processes (default 1)")
    p.add_argument("--out", default=None, help="the set's directory (default: runs/reproduce-TABLE)")
    p.add_argument("--train", action="store_true", help="run each with arl train (one process), not arl run")
    p.add_argument("--layout", action="append", default=None, metavar="NAME",
                   help="maze layouts to run (repeatable; default: every one the project ships)")
    p.add_argument("--methods", nargs="+", default=None, help="a subset of the table's methods (default: all)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a config override applied to every run (repeatable)")
    p.add_argument("--quiet", action="store_true", help="no progress")
    p.set_defaults(func=_reproduce)

    p = sub.add_parser("demo", help="step both of the paper's environments and write pictures of them")
    p.add_argument("--out", default="runs/demo", help="where the pictures go (default: runs/demo)")
    p.add_argument("--episodes", type=int, default=3, help="random episodes per environment and start kind")
    p.set_defaults(func=_demo)
    return parser


def _running_run_args(p: argparse.ArgumentParser, who: str) -> None:
    """The arguments of a command that joins a running run: where it is, how to reach and log in to it."""
    p.add_argument("run", help="the run directory (holding its resolved config.yaml) or its config file")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint of the run's router (default: the one in the config)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="the same overrides as arl run got (e.g. --set service.run_id=mine), applied to the config")
    p.add_argument("--credentials", default=None, metavar="DIR",
                   help=f"the run's credentials folder (default: the config's service.credentials); {who}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a clean message for the errors users make; tracebacks for our own bugs
        from common.arl.reproduce import UsageError
        from common.config import ConfigError
        from common.credentials import CredentialsError
        from common.zenoh_session import ZenohSetupError

        if isinstance(exc, (ConfigError, FileNotFoundError, CredentialsError, UsageError)):
            print(f"arl: {exc}", file=sys.stderr)
            return 2
        if isinstance(exc, ZenohSetupError):  # e.g. no router at the endpoint
            print(f"arl: {exc.one_line()}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
