"""The ARL algorithm (Algorithm 1 of the paper): the two-part episode, the phase clock, a reference runner."""
