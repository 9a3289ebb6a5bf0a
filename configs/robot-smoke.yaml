# A simulated robot, one hardware actor on it and one simulated actor, in well under a minute:
# `arl run configs/robot-smoke.yaml` (docs/robot.md). The hardware actor takes protagonist episodes only
# (from the reset distribution, no adversary on the robot), in real time at 50 Hz; the simulated robot's
# stand-in operator confirms each reset after 0.1 s (a person would entangle the S by hand). The sim
# evaluation is the sim actor's; the hardware actor runs 2 evaluation episodes of its own, apart.
seed: 0
env:
  id: arl/Disentangle-v0
  kwargs:
    horizon: 20
arl:
  adversary: sac
  adversary_horizon: 1
  adversary_episodes: 2
  protagonist_episodes: 4
  iterations: 2
protagonist:
  hidden: [32, 32]
  batch_size: 32
  init_alpha: 0.1
  buffer_size: 5000
  learning_starts: 32
  updates_per_step: 0.5
adversary:
  hidden: [32, 32]
  batch_size: 32
  init_alpha: 0.1
  buffer_size: 5000
  learning_starts: 8
  updates_per_step: 0.5
eval:
  every_iterations: 0
service:
  run_id: robot-smoke
  router_port: 0
  actors: 1
  max_lag_steps: 200
  weights_every_updates: 10
  checkpoint_every_updates: 500
  batch_transitions: 64
  status_every_s: 0.05
  linger_s: 0.3
  robot:
    robot_id: iiwa-sim-0
    hardware_actors: 1
    phases: [protagonist]
    control_hz: 50
    auto_confirm_s: 0.1
    eval_episodes: 2       # at the final evaluation, 2 on the robot from the training starts, reported apart
