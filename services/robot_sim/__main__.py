"""``python -m services.robot_sim --config CONFIG --connect tcp/HOST:7447 [--id ROBOT_ID]``: the simulated
iiwa behind the driver protocol (docs/robot.md), in real time. Its id defaults to ``service.robot.robot_id``."""

from __future__ import annotations

import sys

from services.robot_sim.driver import SERVICE, run
from services.runtime import exit_on_setup_error, parser, service_args


def main() -> int:
    args = parser("robot_sim", "The simulated KUKA iiwa of arl/Disentangle-v0 speaking the robot driver protocol.") \
        .parse_args()
    sa = service_args(SERVICE, args)
    if args.id is None:
        sa.process_id = sa.config.service.robot.robot_id
    return run(sa)


if __name__ == "__main__":
    sys.exit(exit_on_setup_error(SERVICE, main))
