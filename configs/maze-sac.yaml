# Plain SAC on the paper's continuous maze (H_A = 0): the baseline for configs/maze.yaml.
# Train with `arl train configs/maze.yaml`. maze-sac.yaml and maze-ra.yaml are the baselines with the
# same total number of episodes (2 x 10 x iterations).
seed: 0
env:
  id: arl/ContinuousMaze-v0
  kwargs: {}            # the default 15 x 15 layout, reset cell 4 steps from the goal, horizon 100
arl:
  adversary: none
  adversary_horizon: 0
  adversary_episodes: 0
  protagonist_episodes: 20
  iterations: 40
protagonist:
  hidden: [64, 64]
  lr: 3.0e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  learning_starts: 1000
  updates_per_step: 1.0
adversary:
  hidden: [64, 64]
  lr: 3.0e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  learning_starts: 1000
  updates_per_step: 1.0
eval:
  every_iterations: 5
