# The whole distributed system, all phases, in well under a minute: `arl run configs/smoke.yaml`.
# A 5 x 5 maze, tiny networks, 2 iterations of 4 adversary + 4 protagonist episodes, 2 actors.
seed: 0
env:
  id: arl/ContinuousMaze-v0
  kwargs:
    layout: ["#####", "#G..#", "#.#.#", "#S..#", "#####"]
    horizon: 12
arl:
  adversary: sac
  adversary_horizon: 4
  adversary_episodes: 4
  protagonist_episodes: 4
  iterations: 2
protagonist:
  hidden: [32, 32]
  batch_size: 64
  init_alpha: 0.1
  buffer_size: 20000
  learning_starts: 32
  updates_per_step: 1.0
adversary:
  hidden: [32, 32]
  batch_size: 64
  init_alpha: 0.1
  buffer_size: 20000
  learning_starts: 32
  updates_per_step: 1.0
eval:
  every_iterations: 1
service:
  run_id: smoke
  router_port: 0          # any free port on 127.0.0.1
  actors: 2
  max_lag_steps: 64
  weights_every_updates: 20
  checkpoint_every_updates: 200
  batch_transitions: 64
  status_every_s: 0.05
  linger_s: 0.5
