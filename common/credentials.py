"""Who may do what on the router: one Zenoh user per role, and the access-control list of a run.

``arl run`` (and ``arl credentials DIR`` for compose and other hosts) makes a folder of credentials:

    passwords                the router's user/password dictionary (``user:password`` per line)
    <principal>.password     one password per principal, read by the processes of that role

every file mode 0600, the folder 0700. The principals are the services' names, plus ``observer`` for
read-only tools (``arl status``, the launcher's progress line), and the robot's three::

    coordinator  learner_protagonist  learner_adversary  actor  observer  hardware_actor  robot  operator

and, optionally, one per actor id (``arl run`` makes them for its actors; ``arl credentials DIR --actors
ID...``): ``actor.<id>`` (``hardware_actor.<id>`` for a hardware actor) may do what ``actor``
(``hardware_actor``) may, but only under its own id: publish ``transitions/<role>/<id>``, ``episodes/<id>``,
ask ``tickets/<id>``, serve ``status/actor/<id>``, declare ``alive/actor/<id>``. So its credentials cannot
publish under another actor's id. The shared ``actor`` principal stays for replicas scaled from one
credential (compose ``--scale actor=N``), and can. Which one an actor process uses is
:func:`actor_principal`: its own where the folder holds its password file, else the shared one. The
router grants an ``actor.<id>`` its permissions because the dictionary lists that user.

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
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Final

from common.keys import RunKeys, is_valid_id, validate_id
from common.roles import ROLES, learner_service

PRINCIPALS: Final = ("coordinator", "learner_protagonist", "learner_adversary", "actor", "observer",
                     "hardware_actor", "robot", "operator")
"""The Zenoh users of a run: one per role, ``observer`` (read-only), and for robots (docs/robot.md):
``hardware_actor`` (an actor that may also command the robot), ``robot`` (a robot driver) and
``operator`` (the person's tools: reset confirmations and the e-stop's release)."""

ACTOR_KINDS: Final = ("actor", "hardware_actor")
"""The shared principals that have a per-actor form ``<kind>.<actor_id>``."""

DICTIONARY: Final = "passwords"
"""The router's user/password dictionary file in a credentials folder."""


class CredentialsError(RuntimeError):
    """A credentials folder that is missing, incomplete or readable by others."""


def password_file(folder: str | Path, principal: str) -> Path:
    return Path(folder) / f"{principal}.password"


def own_principal(actor_id: str, hardware: bool = False) -> str:
    """The principal of actor ``actor_id`` alone: ``actor.<id>`` (``hardware_actor.<id>``)."""
    return f"{ACTOR_KINDS[hardware]}.{validate_id(actor_id, 'actor id')}"


def actor_of_principal(principal: str) -> tuple[str, str] | None:
    """``(kind, actor_id)`` of a per-actor principal (``kind`` one of :data:`ACTOR_KINDS`), else None."""
    kind, _, actor_id = principal.partition(".")
    return (kind, actor_id) if kind in ACTOR_KINDS and is_valid_id(actor_id) else None


def actor_principal(folder: str | Path | None, actor_id: str, hardware: bool = False) -> str:
    """The principal an actor process authenticates as: its own (:func:`own_principal`) where ``folder``
    holds that password file, else the shared ``actor`` (``hardware_actor``)."""
    own = own_principal(actor_id, hardware)
    return own if folder is not None and password_file(folder, own).exists() else ACTOR_KINDS[hardware]


def make_credentials(folder: str | Path, owner: int | None = None, actors: Iterable[str] = (),
                     hardware_actors: Iterable[str] = ()) -> Path:
    """Write fresh random passwords for every principal into ``folder`` (made 0700 if missing; files
    0600; existing ones are replaced, an earlier actor's own removed), and one per actor id of
    ``actors`` (``hardware_actors``): their own principals. ``owner``: a uid to give the folder and
    files to (needs root; for containers that run as another user). Returns the folder."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    principals = [*PRINCIPALS, *(own_principal(a) for a in actors), *(own_principal(a, True) for a in hardware_actors)]
    passwords = {p: secrets.token_urlsafe(24) for p in principals}  # 192 bits each, [A-Za-z0-9_-]
    for principal, password in passwords.items():
        _write_private(password_file(out, principal), password + "\n")
    _write_private(out / DICTIONARY, "".join(f"{p}:{pw}\n" for p, pw in passwords.items()))
    for stale in out.glob("*.password"):  # an actor's own file of an earlier make: it would pick it, and fail
        if stale.stem not in passwords and actor_of_principal(stale.stem) is not None:
            stale.unlink()
    if owner is not None:
        for path in [out, *(password_file(out, p) for p in passwords), out / DICTIONARY]:
            os.chown(path, owner, -1)
    return out


def dictionary_users(folder: str | Path) -> list[str]:
    """The users of the router's dictionary in ``folder`` (checked private)."""
    dictionary = Path(folder) / DICTIONARY
    _check_private(dictionary)
    return [line.split(":", 1)[0] for line in dictionary.read_text().splitlines() if ":" in line]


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
    if principal not in PRINCIPALS and actor_of_principal(principal) is None:
        raise CredentialsError(f"no principal {principal!r}: expected one of {list(PRINCIPALS)}, "
                               "or actor.<id>, hardware_actor.<id>")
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
    :func:`access_control` for run ``run_id`` (with the per-actor principals its dictionary lists)."""
    actors = [p for p in dictionary_users(folder) if actor_of_principal(p) is not None]
    return {"transport/auth/usrpwd/dictionary_file": str((Path(folder) / DICTIONARY).resolve()),
            "access_control": access_control(run_id, actors)}


def permissions(run_id: str, actors: Iterable[str] = ()) -> dict[str, dict[str, list[str]]]:
    """principal -> what it may do -> key expressions. The verbs:

    ``publish``  put on these keys;
    ``receive``  declare subscribers on these expressions and be sent what is put there;
    ``query``    send queries (``get``) on these expressions and be sent the replies;
    ``serve``    declare queryables on these keys and reply on them (queries reach it from ``serve_any``);
    ``token``    declare liveliness tokens on these keys;
    ``watch``    subscribe to (and query) liveliness tokens under these expressions.

    ``actors``: per-actor principals (:func:`own_principal`) to include.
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
        "actor": _actor(k, None, hardware=False),
        "hardware_actor": _actor(k, None, hardware=True),
        "observer": {
            "publish": [],
            "receive": [k.phase, status_any],
            "query": [k.phase, status_any],
            "serve": [],
            "token": [],
            "watch": [],
        },
    }
    for principal in actors:
        if (found := actor_of_principal(principal)) is None:
            raise CredentialsError(f"{principal!r} is not a per-actor principal (actor.<id>, hardware_actor.<id>)")
        out[principal] = _actor(k, found[1], hardware=found[0] == "hardware_actor")
    robot_state = [k.robot_sub("state"), k.robot_sub("driver_status")]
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


def _actor(k: RunKeys, actor_id: str | None, hardware: bool) -> dict[str, list[str]]:
    """What an actor may do: under its own id ``actor_id``, or under any (None: the shared principal).
    A hardware actor also commands and resets the robots, and reads their state."""
    def own(one: Callable[..., str], every: Callable[..., str], *args: str) -> str:
        """``one(*args, actor_id)``, the key of this actor; ``every(*args)`` for the shared principal."""
        return every(*args) if actor_id is None else one(*args, actor_id)

    may = {
        "publish": [*(own(k.transitions, k.transitions_sub, r) for r in ROLES), own(k.episodes, k.episodes_sub)],
        # the learners' status: what their checkpoints hold (services/actor/retain.py)
        "receive": [k.phase, k.weights_sub(), *(k.status_sub(learner_service(r)) for r in ROLES)],
        "query": [k.phase, k.weights_sub(), own(k.tickets, k.tickets_sub), own(k.status, k.status_sub, "actor")],
        "serve": [own(k.status, k.status_sub, "actor")],
        "token": [own(k.alive, k.alive_sub, "actor")],
        "watch": [],
    }
    if hardware:
        may["publish"] += [k.robot_sub("command"), k.robot_sub("reset")]
        may["receive"] += [k.robot_sub("state"), k.robot_sub("driver_status")]
        may["token"] += [own(k.alive, k.alive_sub, "hardware")]
    return may


def access_control(run_id: str, actors: Iterable[str] = ()) -> dict[str, Any]:
    """The router's ``access_control`` section: deny by default, allow each principal its
    :func:`permissions` (``actors``: the per-actor principals to include)."""
    status_any = RunKeys(run_id).status_sub()
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def allow(principal: str, what: str, flow: str, messages: list[str], keys: list[str]) -> str:
        rule_id = f"{principal}:{what}:{flow}"
        rules.append({"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages,
                      "key_exprs": keys})
        return rule_id

    for principal, may in permissions(run_id, actors).items():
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

