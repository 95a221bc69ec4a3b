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
