"""``python -m services.actor --config CONFIG --connect tcp/HOST:7447``: one actor process."""

from __future__ import annotations

import sys

from services.actor.loop import SERVICE, run
from services.runtime import exit_on_setup_error, parser, service_args

if __name__ == "__main__":
    args = parser(SERVICE, "Run ARL episodes and send transitions to the learners.").parse_args()
    sys.exit(exit_on_setup_error(SERVICE, lambda: run(service_args(SERVICE, args))))
