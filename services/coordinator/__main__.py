"""``python -m services.coordinator --config CONFIG --connect tcp/HOST:7447 --run-dir DIR``."""

from __future__ import annotations

import sys

from services.coordinator.loop import SERVICE, run
from services.runtime import exit_on_setup_error, parser, service_args

if __name__ == "__main__":
    args = parser(SERVICE, "The phase clock of an ARL run, its flow control and its metrics.").parse_args()
    sys.exit(exit_on_setup_error(SERVICE, lambda: run(service_args(SERVICE, args))))
