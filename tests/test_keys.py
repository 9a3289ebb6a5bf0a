"""Key expressions: valid Zenoh keys, one run never reaches another's, ids are checked."""

from __future__ import annotations

import pytest
import zenoh

from common.keys import MAX_ID_LEN, ROLES, InvalidIdError, RunKeys, is_valid_id, validate_id


def every_key(keys: RunKeys) -> list[str]:
    """Every key and subscription expression a run uses (concrete ones with a few ids)."""
    out = [keys.everything, keys.phase, keys.episodes_sub(), keys.weights_sub(), keys.status_sub(),
           keys.alive_sub()]
    for role in ROLES:
        out += [keys.transitions_sub(role), keys.weights(role), keys.value(role)]
        out += [keys.transitions(role, actor) for actor in ("a", "actor-0", "host.1_pid-99")]
    for service, pid in [("actor", "a"), ("coordinator", "c-1"), ("learner_protagonist", "lp")]:
        out += [keys.status(service, pid), keys.alive(service, pid), keys.status_sub(service),
                keys.alive_sub(service), keys.episodes(pid)]
    return out


def test_keys_are_canonical_zenoh_key_expressions() -> None:
    for key in every_key(RunKeys("run-1")):
        assert str(zenoh.KeyExpr(key)) == key  # parses, and is already canonical
        assert key.startswith("arl/run-1/")


@pytest.mark.parametrize(("a", "b"), [("a", "b"), ("a", "ab"), ("ab", "a"), ("run", "run-2"), ("x.y", "x"),
                                      ("transitions", "phase"), ("alive", "status")])
def test_two_runs_never_overlap(a: str, b: str) -> None:
    keys_a, keys_b = RunKeys(a), RunKeys(b)
    for ka in every_key(keys_a):
        for kb in every_key(keys_b):
            assert not zenoh.KeyExpr(ka).intersects(zenoh.KeyExpr(kb)), (ka, kb)


def test_subscriptions_match_what_they_should_and_nothing_else() -> None:
    k = RunKeys("r")

    def matches(sub: str, key: str) -> bool:
        return zenoh.KeyExpr(sub).intersects(zenoh.KeyExpr(key))

    assert matches(k.transitions_sub("adversary"), k.transitions("adversary", "a1"))
    assert not matches(k.transitions_sub("adversary"), k.transitions("protagonist", "a1"))
    assert matches(k.episodes_sub(), k.episodes("a1"))
    assert not matches(k.episodes_sub(), k.transitions("adversary", "a1"))
    assert matches(k.weights_sub(), k.weights("protagonist"))
    assert not matches(k.weights_sub(), k.value("protagonist"))
    assert matches(k.status_sub(), k.status("actor", "a1"))
    assert matches(k.status_sub("actor"), k.status("actor", "a1"))
    assert not matches(k.status_sub("actor"), k.status("coordinator", "c"))
    assert matches(k.alive_sub(), k.alive("actor", "a1"))
    assert not matches(k.alive_sub("coordinator"), k.alive("actor", "a1"))
    assert not matches(k.alive_sub(), k.status("actor", "a1"))
    for key in every_key(k):
        assert matches(k.everything, key)


BAD_IDS = ["", "*", "**", "a*", "a$b", "$*", "a/b", "/", "a#", "a?b", "a b", " a", "a\t", "a\n", "-a", ".a", "..",
           "@a", "a@b", "ä", "x" * (MAX_ID_LEN + 1), "a:b", "a,b"]


@pytest.mark.parametrize("bad", BAD_IDS)
def test_invalid_ids_are_rejected_everywhere(bad: str) -> None:
    assert not is_valid_id(bad)
    with pytest.raises(InvalidIdError):
        validate_id(bad)
    with pytest.raises(InvalidIdError):
        RunKeys(bad)
    k = RunKeys("r")
    for build in (lambda: k.transitions("adversary", bad), lambda: k.episodes(bad),
                  lambda: k.status("actor", bad), lambda: k.status(bad, "a"), lambda: k.alive("actor", bad),
                  lambda: k.alive(bad, "a"), lambda: k.alive_sub(bad), lambda: k.status_sub(bad)):
        with pytest.raises(InvalidIdError):
            build()


@pytest.mark.parametrize("good", ["a", "A", "0", "_", "run-1", "host.example_7", "x" * MAX_ID_LEN, "a-", "a."])
def test_valid_ids(good: str) -> None:
    assert validate_id(good) == good
    assert RunKeys(good).prefix == f"arl/{good}"


def test_non_strings_are_not_ids() -> None:
    for bad in (None, 1, b"abc", ["a"]):
        assert not is_valid_id(bad)
        with pytest.raises(InvalidIdError):
            validate_id(bad, "run id")


def test_roles_are_checked() -> None:
    k = RunKeys("r")
    for build in (lambda: k.transitions("referee", "a"), lambda: k.transitions_sub("*"), lambda: k.weights("**"),
                  lambda: k.value("")):
        with pytest.raises(ValueError):
            build()


def test_the_documented_layout() -> None:
    k = RunKeys("r")
    assert k.transitions("adversary", "a1") == "arl/r/transitions/adversary/a1"
    assert k.transitions_sub("protagonist") == "arl/r/transitions/protagonist/*"
    assert k.episodes("a1") == "arl/r/episodes/a1"
    assert k.phase == "arl/r/phase"
    assert k.weights("protagonist") == "arl/r/weights/protagonist"
    assert k.value() == "arl/r/value/protagonist"
    assert k.status("coordinator", "c") == "arl/r/status/coordinator/c"
    assert k.alive("actor", "a1") == "arl/r/alive/actor/a1"
    assert k.alive_sub() == "arl/r/alive/**"


def test_parse_received_keys() -> None:
    k = RunKeys("r")
    assert k.parse_alive(k.alive("actor", "a1")) == ("actor", "a1")
    assert k.parse_alive(zenoh.KeyExpr(k.alive("coordinator", "c"))) == ("coordinator", "c")
    assert k.actor_of(k.transitions("adversary", "a1")) == "a1"
    assert k.actor_of(k.episodes("a2")) == "a2"
    for bad in ["arl/other/alive/actor/a1", "arl/r/alive/actor", "arl/r/alive/actor/a1/x", "arl/r/status/actor/a1",
                "arl/r/alive/actor/*"]:
        with pytest.raises(ValueError):
            k.parse_alive(bad)
    for bad in ["arl/other/episodes/a1", "arl/r/transitions/referee/a1", "arl/r/phase", "arl/r/episodes/*",
                "arl/r/transitions/adversary/a1/x", "arl/rr/episodes/a1"]:
        with pytest.raises(ValueError):
            k.actor_of(bad)
