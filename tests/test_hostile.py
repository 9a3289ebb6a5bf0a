"""A hostile load against a running ``arl run`` (issue #10 item 5): every bad class of ``bench/hostile.py``
(malformed bytes, wrong schema, oversize, NaN, wrong shapes, forged weights, phases and ``done``,
impersonation, replays, reports and tickets queries without tickets or secrets) sent on 127.0.0.1 with the
credentials that would send it; every message that reaches a service is dropped and counted under its
reason, what the router must refuse gets through to no one, no service crashes or restarts, and the run
completes with exact counts.

It runs the full 10,000 messages of each class (360,000 in all), as ``python bench/hostile.py`` does:
about 45 s of load and 90 s in all on the 2-core development machine (docs/reliability.md)."""

from __future__ import annotations

import importlib
import subprocess
from pathlib import Path
from typing import Any

import pytest

from tests.test_service import check_complete_run, learner_counters, transitions_sent

ROOT = Path(__file__).resolve().parents[1]
PER_CLASS = 10_000
ITERATIONS = 600  # outlasts the load here, with room (it says so when it does not). 130 ran out in CI once
# the learners got faster (44 s of load, the run at its end 46 s from launch); 300 ran out once in 4 runs
# (a load of 104 s; the others 34-41 s, at iteration 120-148 when it ended: ~0.3 s an iteration)


HOSTILE: Any = importlib.import_module("bench.hostile")  # (bench/ is a namespace package beside tests/)


@pytest.mark.slow
def test_a_hostile_load_of_every_bad_class_is_counted_by_reason_and_the_run_completes_exactly(tmp_path: Path) -> None:
    result = HOSTILE.hostile_load(tmp_path, PER_CLASS, ITERATIONS, show=print)
    assert result.crashes == [], result.crashes
    assert result.problems == [], result.problems
    names = [a.name for a in HOSTILE.attack_classes(HOSTILE.RunKeys("x"), (0, "adversary"))]
    assert [o.attack.name for o in result.outcomes] == names  # every class, in order
    for o in result.outcomes:
        assert o.ok and o.sent == PER_CLASS, o.attack.name
        if o.attack.denied:
            assert o.through == 0, o.attack.name  # the router let none through
        else:  # each receiver counted every message under the reason the decoder here gave it
            assert all(o.counted[k] >= n for k, n in o.attack.expect.items()), (o.attack.name, o.counted)
    check_complete_run(tmp_path, subprocess.CompletedProcess([], result.returncode, result.stdout, ""))
    # Nothing hostile was ingested but the one batch the replays copy: every real transition once.
    ingested = sum(learner_counters(tmp_path, role)["ingested"] for role in ("protagonist", "adversary"))
    assert ingested == transitions_sent(tmp_path) + 1
