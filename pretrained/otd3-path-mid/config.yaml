algo: otd3
scenario: train-crowded+train-rooms
eval_scenario: eval-3
seed: 0
num_seeds: 3
num_envs: 256
total_steps: 2800000
buffer_size: 262144
learning_starts: 10000
chunk_steps: 50
eval_every: 8
eval_envs: 64
eval_steps: 240
checkpoint_every: 8
checkpoint_buffer: false
run_dir: reports/mid/runs/otd3-path-mid
resume: ''
progress: true
env:
  num_beams: 360
  obs_bins: 40
  lidar_history: 0
  max_range: 3.5
  lidar_noise_std: 0.0
  action_mode: omni
  dt: 0.25
  substeps: 5
  episode_time: 60.0
  safety_filter: true
  safety_margin: 0.05
  safety_fallback: evade
  path_hint: true
  path_grid: 32
  path_clearance: 0.4
  reward:
    near_threshold: 0.4
learner:
  hidden:
  - 256
  - 256
  batch_size: 1024
  discount: 0.99
  actor_lr: 0.003
  critic_lr: 0.003
  tau: 0.003
  policy_noise: 0.2
  noise_clip: 0.5
  policy_delay: 2
  expl_noise: 0.1
  max_grad_norm: 10.0
  reward_scale: 0.01
  updates_per_step: 2
  egocentric: false
  override_reward: -2500.0
  dqn_lr: 0.0003
  dqn_levels: 3
  eps_start: 1.0
  eps_end: 0.05
  eps_decay_steps: 200000
  target_update_every: 0
her:
  strategy: none
  k: 1
  ratio: 0.5
curriculum:
  enabled: true
  first: train-static
  first_episodes: 5000
