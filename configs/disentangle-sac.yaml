# Plain SAC on the robot-arm disentangling task (H_A = 0), the paper's baseline for configs/disentangle.yaml:
# the same 10,000 episodes, 5 SAC updates per env step, [64, 64] networks, lr 3e-4.
# That is ~5 M gradient steps per role: days on a CPU. Try `--set arl.iterations=5` first.
seed: 0
env:
  id: arl/Disentangle-v0
  kwargs: {}            # gamma 0.99, horizon 100, at most 0.02 rad per joint and step
arl:
  adversary: none
  adversary_horizon: 0
  adversary_episodes: 0
  protagonist_episodes: 20
  iterations: 500
protagonist:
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
  run_id: disentangle-sac          # arl run: runs/disentangle-sac/, keys under arl/disentangle-sac/
