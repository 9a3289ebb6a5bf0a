# ASAC on the robot-arm disentangling task, as the paper's best test-set result ("ASAC10, H_A = 1"):
# a learning adversary acts 1 step from one of the 4 training starts, K_A = K_P = 10, 5 SAC updates per
# env step, [64, 64] networks, lr 3e-4, 10,000 episodes in all (N = 500).
# That is ~5 M gradient steps per role: days on a CPU. Try `--set arl.iterations=5` first.
# `arl reproduce disentangle` runs it (and SAC, H_A = 5, 10) at a CPU budget: 5,000 episodes, 1 update per step.
seed: 0
env:
  id: arl/Disentangle-v0
  kwargs: {}            # gamma 0.99, horizon 100, at most 0.02 rad per joint and step
arl:
  adversary: sac
  adversary_horizon: 1
  adversary_episodes: 10
  protagonist_episodes: 10
  iterations: 500
protagonist:
  hidden: [64, 64]
  lr: 3.0e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  learning_starts: 1000
  updates_per_step: 5.0
adversary:
  hidden: [64, 64]
  lr: 3.0e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  learning_starts: 1000
  updates_per_step: 5.0
eval:
  every_iterations: 10
service:
  run_id: disentangle          # arl run: runs/disentangle/, keys under arl/disentangle/
