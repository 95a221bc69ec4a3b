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

# The committed experiment policies on the demo's fresh hard scene (pipelines/demo.py, `pipeline:
# experiment_policies`): `vo-rl evaluate --config configs/demo.yaml --section experiment_policies`.
# Merged over `train` above, whose env settings are vo_rl's defaults, the experiment's too (a test
# holds the two equal): only the split differs.
experiment_policies:
  splits:
    train: []                  # none: the policies were trained by `make experiment`
    test: ["DemoHardTest/*"]
  env:
    frontend_state: true       # as configs/experiment.yaml (the policies read their own layout anyway)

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
  # Part two: the experiment's committed policies (results/experiment/policies, packed by
  # `vo-rl report`) and PSO results against OpenVINS defaults on a hard 640 px scene generated here
  # with a seed no experiment uses (experiment: 0 and 1000, calibration: 7). Skipped, with one line,
  # while results/experiment/policies/policies.json does not exist. Sized to add about a minute.
  experiment_policies:
    policies: results/experiment/policies
    pso: [results/experiment/pso_s1.yaml, results/experiment/pso_s3.yaml]
    env: DemoHardTest
    seed: 4242
    frames: 8                  # at 10 Hz: 15 updates at 20 Hz
    size: 640
    rates_hz: [20]
    s: [1, 3]
    section: experiment_policies
    data_dir: data/demo/experiment_policies
    results_dir: results/demo/experiment_policies
