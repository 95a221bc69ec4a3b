# Training of the adaptive frontend, loaded by vo_rl.rl.train.TrainConfig (section `train`).
# Defaults are the seed paper's ("Training Details", Table III). Other sections (`demo`) are
# partial overrides merged over `train`: `vo-rl train ... --section demo`.
# `pretrain` configures `vo-rl pretrain-encoder` (vo_rl.encoder.pretrain.PretrainConfig).
train:
  total_steps: 50000000        # environment transitions (5e7)
  n_envs: 256                  # parallel environments
  seed: 0
  device: auto                 # torch device for PPO: auto | cpu | cuda | cuda:N
  vec_env: subproc             # subproc (spawned workers) | dummy (one process)
  workers: 0                   # worker processes for subproc, n_envs split among them (0: one per usable core)
  checkpoint_every: 1000000    # transitions between checkpoints (rounded up to whole rollouts)
  keep_checkpoints: 0          # newest checkpoints kept (0: all)
  torch_threads: 1             # learner threads in PPO updates (0: torch default); rollouts use 1
  encoder: ""                  # frozen encoder dir from `vo-rl pretrain-encoder` (or --encoder)
  splits:                      # trajectory keys ENV/DIFFICULTY/TRAJ or fnmatch patterns
    train: []                  # empty: every complete trajectory not in test
    test: []
  env:
    updates_per_step: 1        # K frontend updates per decision (paper: 1 in training, 4 on real data)
    max_episode_steps: 0       # 0: episodes end at a trajectory's end only
    fourier_bands: 17          # privileged frame-index encoding
    frontend_state: false      # beyond the paper: also show the actor the previous step's budget
                               # load and KLT/RANSAC losses (obs 139 instead of 135)
    reward:
      s: 1.0                   # constraint multiplier: 1 (Jetson TX2 budget) or 3 (three times tighter)
      budget_ms: 100.0
    runtime_model:             # Table II (AMD Ryzen 9 9950X3D); `vo-rl calibrate-runtime` fits another
      tau_c_us: 187.9201
      nu1: 0.0731
      nu2: 0.0166
      nu3: 0.0010
      nu4: 2.4456
      nu5: 0.1042
      nu6: 0.0050
      beta0: 10.0
    frontend: {}               # FrontendConfig overrides (OpenVINS defaults: num_pts 200, grid 5x5, ...)
    loader:
      shuffle: true            # seeded random trajectory order per pass
      prefetch: true           # background read of the next zarr chunk
      schedule:
        regimes: [nominal, blur, blur_noise]
        probabilities: [0.4, 0.3, 0.3]   # first draw; a switch renormalises over the others
        min_hold: 16           # L ~ U{min_hold..max_hold} loader steps
        max_hold: 64
  ppo:
    gamma: 0.99
    gae_lambda: 0.95
    n_epochs: 5
    clip_range: 0.2
    ent_coef: 0.001
    n_steps: 128               # rollout steps per env: 256 x 128 = 32768 transitions per update
    batch_size: 2048
    lr_start: 1.0e-4           # linear decay over training
    lr_end: 1.0e-5
    vf_coef: 0.5
    max_grad_norm: 0.5
    net_pi: [256, 256]
    net_vf: [256, 256]
    activation: tanh
    log_std_init: 0.0
    init_action: ""            # "": SB3's (the action space's centre); static:... or a pso .yaml

# `make demo`: a short run on the fixture scenes (2 workers, a few thousand transitions).
demo:
  total_steps: 4096
  n_envs: 2
  checkpoint_every: 1024
  ppo:
    n_steps: 256
    batch_size: 128
    lr_start: 3.0e-4
    lr_end: 3.0e-5

pretrain:
  steps: 20000
  seed: 0
  buffer_size: 2048            # replay memory ~ 2 x buffer_size x H x W bytes (1.6 GB at 640x640)
  batch_size: 64
  learning_rate: 3.0e-4
  learning_starts: 256
  gradient_steps: 1
  net_arch: [64, 64]
  ransac_px: 2.0
  epe_cap_px: 20.0
  device: auto
  torch_threads: 1             # intra-op CPU threads (0: torch default); 1 avoids OpenMP spin contention
  # splits: default to train.splits (the encoder never sees the test split)
