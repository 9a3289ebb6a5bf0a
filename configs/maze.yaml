# ASAC on the paper's continuous maze: a learning adversary for H_A = 100 steps, K_A = K_P = 10.
# Train with `arl train configs/maze.yaml`. maze-sac.yaml and maze-ra.yaml are the baselines with the
# same total number of episodes (2 x 10 x iterations = 4,000, the budget of docs/results.md's table).
seed: 0
env:
  id: arl/ContinuousMaze-v0
  kwargs: {}            # the default 15 x 15 layout, reset cell 4 steps from the goal, horizon 100
arl:
  adversary: sac
  adversary_horizon: 100
  adversary_episodes: 10
  protagonist_episodes: 10
  iterations: 200
  # Extensions (docs/algorithm.md; arl reproduce maze's ASAC*-paper turn them off): the adversary
  # holds each action for 10 steps, so its random exploration travels along corridors.
  adversary_action_repeat: 10
protagonist:
  hidden: [64, 64]
  lr: 3.0e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  init_alpha: 0.1       # the maze's rewards are ~0.05 a step: an entropy weight of 1 would drown them
  learning_starts: 1000
  updates_per_step: 1.0
adversary:
  hidden: [64, 64]
  lr: 3.0e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  init_alpha: 0.1       # the maze's rewards are ~0.05 a step: an entropy weight of 1 would drown them
  learning_starts: 1000
  updates_per_step: 1.0
eval:
  every_iterations: 5
service:
  run_id: maze          # arl run: runs/maze/, keys under arl/maze/
