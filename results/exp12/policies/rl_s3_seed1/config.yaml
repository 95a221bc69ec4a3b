total_steps: 368640
n_envs: 2
seed: 1
device: auto
vec_env: subproc
workers: 0
checkpoint_every: 2048
keep_checkpoints: 2
torch_threads: 1
encoder: /work/exp12/runs/exp12/encoder
splits:
  train:
  - HardTrain*
  test:
  - HardTest*
env:
  updates_per_step: 1
  max_episode_steps: 0
  fourier_bands: 17
  frontend:
    num_pts: 200
    grid_x: 5
    grid_y: 5
    min_px_dist: 10
    border_px: 10
    pyr_levels: 5
    klt_max_iter: 30
    klt_eps: 0.01
    klt_min_eig: 0.0001
    ransac_confidence: 0.999
    ransac_max_iter: 1000
    ransac_min_points: 10
    ransac_seed: -1
    histogram: histogram
    clahe_clip_limit: 10.0
    clahe_tiles: 8
    subpix_half_win: 5
    subpix_max_iter: 20
    subpix_eps: 0.001
  reward:
    s: 3.0
    budget_ms: 100.0
  runtime_model:
    tau_c_us: 187.9201
    nu1: 0.0731
    nu2: 0.0166
    nu3: 0.001
    nu4: 2.4456
    nu5: 0.1042
    nu6: 0.005
    beta0: 10.0
    platform: AMD Ryzen 9 9950X3D (seed paper, Table II)
  loader:
    schedule:
      regimes:
      - nominal
      - blur
      - blur_noise
      probabilities:
      - 0.4
      - 0.3
      - 0.3
      min_hold: 16
      max_hold: 64
    shuffle: true
    prefetch: true
  frontend_state: true
ppo:
  gamma: 0.99
  gae_lambda: 0.95
  n_epochs: 10
  clip_range: 0.2
  ent_coef: 0.001
  n_steps: 256
  batch_size: 128
  lr_start: 0.0003
  lr_end: 3.0e-05
  vf_coef: 0.5
  max_grad_norm: 0.5
  net_pi:
  - 256
  - 256
  net_vf:
  - 256
  - 256
  activation: tanh
  log_std_init: -1.0
  init_action: /work/exp12/results/exp12/pso_s3.yaml
