# The RA baseline on the continuous maze: a uniformly random adversary for H_A = 100 steps.
# Same total number of episodes as configs/maze.yaml (ASAC): 20 x iterations.
seed: 0
env:
  id: arl/ContinuousMaze-v0
  kwargs: {}            # the default 15 x 15 layout, reset cell 4 steps from the goal, horizon 100
arl:
  adversary: random
  adversary_horizon: 100
  adversary_episodes: 0
  protagonist_episodes: 20
  iterations: 200
protagonist:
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
  run_id: maze-ra          # arl run: runs/maze-ra/, keys under arl/maze-ra/
