"""Who may do what on the router: one Zenoh user per role, and the access-control list of a run.

``arl run`` (and ``arl credentials DIR`` for compose and other hosts) makes a folder of credentials:

    passwords                the router's user/password dictionary (``user:password`` per line)
    <principal>.password     one password per principal, read by the processes of that role

every file mode 0600, the folder 0700. The principals are the services' names, plus ``observer`` for
read-only tools (``arl status``, the launcher's progress line), and the robot's three::

    coordinator  learner_protagonist  learner_adversary  actor  observer  hardware_actor  robot  operator

Every principal may engage the run's e-stop (``estop/engage``); only ``operator`` may release it.

A process authenticates as its principal (Zenoh ``transport/auth/usrpwd``: :func:`client_overrides`);
the router checks the password against the dictionary and applies :func:`access_control` to everything
each session declares, publishes and queries (``default_permission: deny``; the matrix is in
docs/reliability.md). An unauthenticated client cannot connect at all. Everything lives in the router's
process: what a Python session opened in router mode puts itself is not checked (Zenoh checks only what
crosses a link), so no service runs inside the router.

Facts this is built on (measured with eclipse-zenoh 1.10.2, and checked by ``tests/test_security.py``):
rules match declarations and queries by inclusion (a subscriber or query on ``arl/<run>/**`` is refused
where only ``arl/<run>/weights/*`` is allowed), so each key expression a service declares is listed as
it declares it; a query travels ``ingress`` from its sender and ``egress`` to every queryable it
reaches, and its replies the other way, so both ends need their half.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from pathlib import Path
from typing import Any, Final

from common.keys import RunKeys
from common.roles import ROLES, learner_service

PRINCIPALS: Final = ("coordinator", "learner_protagonist", "learner_adversary", "actor", "observer",
                     "hardware_actor", "robot", "operator")
"""The Zenoh users of a run: one per role, ``observer`` (read-only), and for robots (docs/robot.md):
``hardware_actor`` (an actor that may also command the robot), ``robot`` (a robot driver) and
``operator`` (the person's tools: reset confirmations and the e-stop's release)."""

DICTIONARY: Final = "passwords"
"""The router's user/password dictionary file in a credentials folder."""


class CredentialsError(RuntimeError):
    """A credentials folder that is missing, incomplete or readable by others."""


def password_file(folder: str | Path, principal: str) -> Path:
    return Path(folder) / f"{principal}.password"


def make_credentials(folder: str | Path, owner: int | None = None) -> Path:
    """Write fresh random passwords for every principal into ``folder`` (made 0700 if missing; files
    0600; existing ones are replaced). ``owner``: a uid to give the folder and files to (needs root;
    for containers that run as another user). Returns the folder."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    passwords = {p: secrets.token_urlsafe(24) for p in PRINCIPALS}  # 192 bits each, [A-Za-z0-9_-]
    for principal, password in passwords.items():
        _write_private(password_file(out, principal), password + "\n")
    _write_private(out / DICTIONARY, "".join(f"{p}:{pw}\n" for p, pw in passwords.items()))
    if owner is not None:
        for path in [out, *(password_file(out, p) for p in PRINCIPALS), out / DICTIONARY]:
            os.chown(path, owner, -1)
    return out


def _write_private(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def read_password(folder: str | Path, principal: str) -> str:
    """The password of ``principal`` in ``folder``; :class:`CredentialsError` if missing or not private."""
    if principal not in PRINCIPALS:
        raise CredentialsError(f"no principal {principal!r}: expected one of {list(PRINCIPALS)}")
    path = password_file(folder, principal)
    _check_private(path)
    password = path.read_text().strip()
    if not password:
        raise CredentialsError(f"{path} is empty")
    return password


def _check_private(path: Path) -> None:
    try:
        mode = path.stat().st_mode
    except OSError as exc:
        raise CredentialsError(f"cannot read credentials {path}: {exc} (make them with `arl credentials DIR`)") from exc
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise CredentialsError(f"{path} is readable by others (mode {stat.S_IMODE(mode):o}): chmod 600 it")


def client_overrides(folder: str | Path, principal: str) -> dict[str, Any]:
    """Zenoh config overrides that make a client authenticate as ``principal``."""
    return {"transport/auth/usrpwd/user": principal,
            "transport/auth/usrpwd/password": read_password(folder, principal)}


def router_overrides(folder: str | Path, run_id: str) -> dict[str, Any]:
    """Zenoh config overrides of a router that admits only the principals of ``folder`` and applies
    :func:`access_control` for run ``run_id``."""
    dictionary = Path(folder) / DICTIONARY
    _check_private(dictionary)
    return {"transport/auth/usrpwd/dictionary_file": str(dictionary.resolve()),
            "access_control": access_control(run_id)}


def permissions(run_id: str) -> dict[str, dict[str, list[str]]]:
    """principal -> what it may do -> key expressions. The verbs:

    ``publish``  put on these keys;
    ``receive``  declare subscribers on these expressions and be sent what is put there;
    ``query``    send queries (``get``) on these expressions and be sent the replies;
    ``serve``    declare queryables on these keys and reply on them (queries reach it from ``serve_any``);
    ``token``    declare liveliness tokens on these keys;
    ``watch``    subscribe to (and query) liveliness tokens under these expressions.
    """
    k = RunKeys(run_id)
    status_any = k.status_sub()
    learners = {learner_service(r): r for r in ROLES}
    out: dict[str, dict[str, list[str]]] = {
        "coordinator": {
            "publish": [k.phase],
            "receive": [k.episodes_sub(), k.weights_sub(), k.value("protagonist"),
                        *(k.status_sub(name) for name in learners)],
            "query": [k.status_sub("coordinator")],
            "serve": [k.phase, *(k.weights(r) for r in ROLES), k.value("protagonist"), k.tickets_sub(),
                      k.status_sub("coordinator")],
            "token": [k.alive_sub("coordinator")],
            "watch": [k.alive_sub()],
        },
        "actor": {
            "publish": [f"{k.prefix}/transitions/*/*", k.episodes_sub()],
            # the learners' status: what their checkpoints hold (services/actor/retain.py)
            "receive": [k.phase, k.weights_sub(), *(k.status_sub(name) for name in learners)],
            "query": [k.phase, k.weights_sub(), k.tickets_sub(), k.status_sub("actor")],
            "serve": [k.status_sub("actor")],
            "token": [k.alive_sub("actor")],
            "watch": [],
        },
        "observer": {
            "publish": [],
            "receive": [k.phase, status_any],
            "query": [k.phase, status_any],
            "serve": [],
            "token": [],
            "watch": [],
        },
    }
    robot_state = [k.robot_sub("state"), k.robot_sub("driver_status")]
    out["hardware_actor"] = {
        **{verb: list(keys) for verb, keys in out["actor"].items()},
        "publish": [*out["actor"]["publish"], k.robot_sub("command"), k.robot_sub("reset")],
        "receive": [*out["actor"]["receive"], *robot_state],
        "token": [k.alive_sub("actor"), k.alive_sub("hardware")],
    }
    out["robot"] = {
        "publish": list(robot_state),
        "receive": [k.robot_sub("command"), k.robot_sub("reset"), k.robot_sub("confirm"), k.estop_engage,
                    k.estop_release],
        "query": [],
        "serve": [k.status_sub("robot")],
        "token": [k.alive_sub("robot")],
        "watch": [],
    }
    out["operator"] = {
        "publish": [k.robot_sub("confirm"), k.estop_release],
        "receive": [*robot_state, status_any],
        "query": [status_any],
        "serve": [],
        "token": [],
        "watch": [],
    }
    for name, role in learners.items():
        out[name] = {
            "publish": [k.weights(role), k.value(role), k.status_sub(name)],
            "receive": [k.transitions_sub(role), k.phase, *([k.value("protagonist")] if role == "adversary" else [])],
            "query": [k.phase, k.weights(role), k.status_sub(name),
                      *([k.value("protagonist")] if role == "adversary" else [])],
            "serve": [k.status_sub(name)],
            "token": [k.alive_sub(name)],
            "watch": [],
        }
    for may in out.values():  # anyone may stop the robots
        may["publish"] = [*may["publish"], k.estop_engage]
    return out


def access_control(run_id: str) -> dict[str, Any]:
    """The router's ``access_control`` section: deny by default, allow each principal its
    :func:`permissions`."""
    status_any = RunKeys(run_id).status_sub()
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def allow(principal: str, what: str, flow: str, messages: list[str], keys: list[str]) -> str:
        rule_id = f"{principal}:{what}:{flow}"
        rules.append({"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages,
                      "key_exprs": keys})
        return rule_id

    for principal, may in permissions(run_id).items():
        ids = []
        if may["publish"]:
            ids.append(allow(principal, "publish", "ingress", ["put"], may["publish"]))
            # A publisher asks the router who subscribes (writer-side filtering): without being told, it
            # sends nothing at all.
            # Subscribers declare wildcards (weights/*) and declarations match by inclusion: widen the key.
            told = sorted({*may["publish"], *(key.rsplit("/", 1)[0] + "/*" for key in may["publish"])})
            ids.append(allow(principal, "publish", "egress", ["declare_subscriber"], told))
        if may["receive"]:
            ids.append(allow(principal, "receive", "ingress", ["declare_subscriber"], may["receive"]))
            ids.append(allow(principal, "receive", "egress", ["put"], may["receive"]))
        if may["query"]:
            ids.append(allow(principal, "query", "ingress", ["query"], may["query"]))
            ids.append(allow(principal, "query", "egress", ["reply", "declare_queryable"], may["query"]))
        if may["serve"]:
            ids.append(allow(principal, "serve", "ingress", ["declare_queryable", "reply"], may["serve"]))
            # A query reaches a queryable only if it may go there: `arl status` asks status/** at once.
            ids.append(allow(principal, "serve", "egress", ["query"], [*may["serve"], status_any]))
        if may["token"]:
            ids.append(allow(principal, "token", "ingress", ["liveliness_token"], may["token"]))
        if may["watch"]:
            ids.append(allow(principal, "watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                             may["watch"]))
            ids.append(allow(principal, "watch", "egress", ["liveliness_token", "reply"], may["watch"]))
        subjects.append({"id": principal, "usernames": [principal]})
        policies.append({"id": principal, "rules": ids, "subjects": [principal]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="arl credentials", description=(
        "Make a folder of fresh Zenoh credentials for a run: one password per role and the router's "
        "dictionary (files 0600). Give it to every process with --set service.credentials=DIR."))
    p.add_argument("folder")
    p.add_argument("--owner", type=int, default=None, help="uid to give the files to (needs root), e.g. 10001")
    args = p.parse_args(argv)
    out = make_credentials(args.folder, args.owner)
    print(f"credentials for {', '.join(PRINCIPALS)} in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
