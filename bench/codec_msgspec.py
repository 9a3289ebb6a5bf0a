"""msgspec's best case on the codec's bytes, for ``python bench/codec.py --msgspec`` (needs msgspec, which is
no dependency of the project: the alternative the message declarations were measured against)."""

import math
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
import numpy as np
from msgspec import Meta, Struct

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from codec import ACT, OBS, RUN, per_call_s, robot_messages, run_messages

import common.messages as today
import common.robot_protocol as today_robot
from common.codec import unpack

Count = Annotated[int, Meta(ge=0, le=2**63 - 1)]
Ident = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_][A-Za-z0-9._-]{0,63}$")]
PhaseName = Literal["adversary", "protagonist", "evaluation", "done"]


class Arr(Struct, forbid_unknown_fields=True):
    dtype: str
    shape: list[int]
    data: bytes


class Env(Struct, forbid_unknown_fields=True, tag_field="kind"):
    schema: Literal[5]
    run_id: str


class Episode(Env, tag="episode"):
    actor_id: Ident
    episode_id: Count
    iteration: Count
    phase: PhaseName
    is_eval: bool
    start: str | int | list[float]
    start_index: Annotated[int, Meta(ge=-1)]
    protagonist_return: float
    adversary_return: float
    success: bool
    terminated: bool
    adversary_steps: Count
    protagonist_steps: Count
    adversary_version: Count
    protagonist_version: Count
    actor_steps: Count
    handover: list[float]
    actor_kind: Literal["sim", "hardware"]
    robot_id: str
    stop_reason: str


class Status(Env, tag="status"):
    service: Ident
    process_id: Ident
    time: float
    counters: dict[str, int | float]
    dropped: dict[str, Count]
    info: dict[str, object]


class Transitions(Env, tag="transitions"):
    role: Literal["adversary", "protagonist"]
    actor_id: Ident
    seq: Count
    iteration: Count
    phase: Literal["adversary", "protagonist"]
    episode_ids: Arr
    policy_versions: Arr
    obs: Arr
    actions: Arr
    rewards: Arr
    next_obs: Arr
    terminated: Arr
    truncated: Arr
    actor_kind: Literal["sim", "hardware"]
    robot_id: str


class JointState(Struct, forbid_unknown_fields=True, tag_field="kind", tag="joint_state"):
    schema: Literal[1]
    robot_id: Ident
    seq: Count
    time: Annotated[float, Meta(ge=0)]
    positions: Annotated[list[float], Meta(min_length=1, max_length=32)]
    velocities: Annotated[list[float], Meta(min_length=1, max_length=32)]
    command_seq: Annotated[int, Meta(ge=-1)]
    state: str


def reference(repeats: int) -> None:
    """Print the codec's decode time and msgspec's on the same bytes (CPU microseconds a call)."""
    wire = {"float32": np.dtype("<f4"), "int64": np.dtype("<i8"), "bool": np.dtype("u1"), "uint8": np.dtype("u1")}

    def arrays(m: Any) -> None:  # what msgspec cannot do: the numpy views and their checks, as the codec does
        out = {}
        for name in ("episode_ids", "policy_versions", "obs", "actions", "rewards", "next_obs", "terminated",
                     "truncated"):
            a = getattr(m, name)
            dt = wire[a.dtype]
            if len(a.data) != math.prod(a.shape) * dt.itemsize:
                raise ValueError(name)
            arr = np.frombuffer(a.data, dt).reshape(a.shape)
            if (dt.kind == "f" and not np.isfinite(arr).all()) or (dt.kind == "u" and arr.max() > 1):
                raise ValueError(name)
            out[name] = arr
        n = out["rewards"].shape[0]
        if out["obs"].shape != (n, OBS) or out["actions"].shape != (n, ACT) or out["next_obs"].shape != (n, OBS):
            raise ValueError("shape")
        if out["episode_ids"].min() < 0 or out["policy_versions"].min() < 0:
            raise ValueError("range")

    msgs, robot = run_messages(today), robot_messages(today_robot)
    shape = today.RunShape(RUN, OBS, ACT)
    cases = [("episode", today.encode(msgs["episode"]), Episode, None, today.DEFAULT_LIMITS),
             ("status", today.encode(msgs["status"]), Status, None, today.DEFAULT_LIMITS),
             ("transitions", today.encode(msgs["transitions"]), Transitions, arrays, today.DEFAULT_LIMITS),
             ("joint_state", today_robot.encode_robot(robot["joint_state"]), JointState, None, today_robot.LIMITS)]
    print(f"{'kind':<15} {'codec us':>9} {'msgspec direct':>15} {'bounded':>8}")
    for kind, data, cls, post, limits in cases:
        decoder = msgspec.msgpack.Decoder(cls)

        def ours(d: bytes = data, k: str = kind) -> Any:
            return today_robot.decode_robot(d, today_robot.JointState) if k == "joint_state" else today.decode(d, shape)

        def direct(d: bytes = data, dec: Any = decoder, p: Any = post) -> None:
            m = dec.decode(d)
            if p:
                p(m)

        def bounded(d: bytes = data, c: Any = cls, p: Any = post, lim: Any = limits) -> None:
            m = msgspec.convert(unpack(d, lim), c)
            if p:
                p(m)

        best = [min(per_call_s(fn) for _ in range(repeats)) * 1e6 for fn in (ours, direct, bounded)]
        print(f"{kind:<15} {best[0]:>9.2f} {best[1]:>15.2f} {best[2]:>8.2f}")
