"""The adversary learner service (see services/learner_loop.py)."""
