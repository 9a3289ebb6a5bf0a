"""The simulated robot: ``python -m services.robot_sim`` (see :mod:`services.robot_sim.driver`)."""
