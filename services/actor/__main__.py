"""``python -m services.actor --config CONFIG --connect tcp/HOST:7447 [--robot ROBOT_ID]``: one actor process
(with ``--robot``, a hardware actor stepping that robot through the driver protocol, docs/robot.md)."""

from __future__ import annotations

import sys

from common.keys import is_valid_id
from services.actor.loop import SERVICE, run
from services.runtime import exit_on_setup_error, parser, service_args


def main() -> int:
    p = parser(SERVICE, "Run ARL episodes and send transitions to the learners.")
    p.add_argument("--robot", default=None, metavar="ROBOT_ID",
                   help="a hardware actor: step this robot (its driver, docs/robot.md) instead of a simulated env")
    args = p.parse_args()
    if args.robot is not None and not is_valid_id(args.robot):
        p.error(f"--robot: {args.robot!r} is not an id (1-64 characters of [A-Za-z0-9._-])")
    sa = service_args(SERVICE, args)
    if args.robot is not None:
        sa.extra["robot"] = args.robot
    return run(sa)


if __name__ == "__main__":
    sys.exit(exit_on_setup_error(SERVICE, main))
