"""The coordinator service: phase clock, flow control, membership, evaluation, metrics."""
