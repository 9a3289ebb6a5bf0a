# Plain SAC on the paper's continuous maze (H_A = 0): the baseline for configs/maze.yaml.
# Same total number of episodes as configs/maze.yaml (ASAC): 20 x iterations.
seed: 0
env:
  id: arl/ContinuousMaze-v0
  kwargs: {}            # the default 15 x 15 layout, reset cell 4 steps from the goal, horizon 100
arl:
  adversary: none
  adversary_horizon: 0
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
  run_id: maze-sac          # arl run: runs/maze-sac/, keys under arl/maze-sac/
