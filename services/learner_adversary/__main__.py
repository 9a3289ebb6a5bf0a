"""``python -m services.learner_adversary --config CONFIG --connect tcp/HOST:7447``: the adversary learner."""

from __future__ import annotations

import sys

from services.learner_loop import main

if __name__ == "__main__":
    sys.exit(main("adversary"))
