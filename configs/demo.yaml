# `make demo`: the paper's settings (vo_rl.rl.train.TrainConfig defaults) scaled down to fixture
# scenes on a 2-core machine. Only what differs from the defaults is written here.
train:
  total_steps: 6144
  n_envs: 2
  checkpoint_every: 2048
  splits:
    train: ["DemoTrain/*"]     # the paper: one sequence per training environment
    test: ["DemoTest/*"]       # unseen environment
  ppo:
    n_steps: 256
    batch_size: 128
    lr_start: 3.0e-4
    lr_end: 3.0e-5

pretrain:
  steps: 800
  batch_size: 32
  buffer_size: 512
  learning_starts: 64
  splits:
    train: ["DemoTrain/*"]
    test: ["DemoTest/*"]

# The demo pipeline itself (pipelines/demo.py): fixture scenes, rates, baselines, outputs.
pipeline:
  size: 128                    # px, square fixture frames
  frames: 60                   # per trajectory, at 10 Hz
  seed: 0                      # training scenes; the test scenes use seed + 1
  train_trajectories: 2        # DemoTrain/Data_easy/P000..
  test_trajectories: 1         # DemoTest/Data_easy/P000
  rates_hz: [10, 20, 40]
  track_trajectory: DemoTest/Data_easy/P000   # `vo-rl track` at OpenVINS parameters, 20 Hz
  pso: {budget: 24, particles: 6}
  s: [1, 3]
  workers: 2
  data_dir: data/demo
  encoder_dir: runs/demo/encoder
  run_dir: runs/demo/rl
  results_dir: results/demo

