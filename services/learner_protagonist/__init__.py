"""The protagonist learner service (see services/learner_loop.py)."""
