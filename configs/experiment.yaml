# `make experiment` (pipelines/experiment.py): the paper's protocol on hard synthetic scenes at a
# size a 2-core machine runs. Sections:
#   train, s1, s3       vo-rl train / pso / evaluate / headroom settings (s1 and s3 are merged over
#                       train, they set the constraint multiplier of the PPO runs)
#   tiny, tiny_s1, ...  the same at a smoke-test size (`python pipelines/experiment.py --tiny`)
#   pretrain            vo-rl pretrain-encoder
#   pipeline            the pipeline's own constants (scenes, rates, seeds, budgets, outputs)
#   pipeline_tiny       overrides of `pipeline` for --tiny
#   paper               documentation only: the full-scale settings and their projected cost
# Only what differs from vo_rl.rl.train.TrainConfig's defaults (the paper's) is written here.

train:
  total_steps: 20480           # 40 PPO updates of n_envs x n_steps = 512 transitions
  n_envs: 2                    # one env per core
  checkpoint_every: 2048
  keep_checkpoints: 2
  splits:
    train: ["HardTrain*"]      # one sequence per training environment, at 10, 20 and 40 Hz
    test: ["HardTest*"]        # unseen environments
  env:
    reward: {s: 1.0}
    # Beyond the paper: the actor also sees the previous step's budget load and KLT/RANSAC losses
    # (docs/training.md). The second run's policies (paper observation) learned scene-specific
    # settings that held on the training scenes (+7.1 % over PSO) and not on unseen ones (-0.5 %);
    # the budget load is the same signal in every scene.
    frontend_state: true
  ppo:
    n_steps: 256               # rollout per env: 2 x 256 = 512 transitions per update (many small
    batch_size: 128            # updates: a small budget learns more from 40 updates than from 10)
    n_epochs: 10
    lr_start: 3.0e-4
    lr_end: 3.0e-5
    # The policy starts at PSO's setting (pipeline rl_init); a std of 1 (SB3's log_std 0) would
    # sample nearly the whole [-1, 1] action box around it. 0.37 explores near it.
    log_std_init: -1.0

s1:
  env: {reward: {s: 1.0}}
s3:
  # the goal is stated at s = 3: 8 x the transitions (320 updates). The third run trained to
  # 61 440 (as the second, so that the two differ only in the observation), was evaluated there
  # (the RL_61440 rows), resumed to 102 400 (RL_102400), to 163 840 (RL_163840), to 245 760
  # (RL_245760), to 286 720 (RL_286720) and to 368 640 (results/experiment/NOTES.md)
  total_steps: 368640
  env: {reward: {s: 3.0}}

# Smoke-test size: a few PPO updates, seconds each (the whole --tiny pipeline: 456 s at load 17).
tiny: &tiny
  total_steps: 128
  n_envs: 1
  vec_env: dummy
  checkpoint_every: 64
  ppo: {n_steps: 64, batch_size: 32, n_epochs: 1}
tiny_s1:
  <<: *tiny
  env: {reward: {s: 1.0}}
tiny_s3:
  <<: *tiny
  env: {reward: {s: 3.0}}

pretrain:
  steps: 1500
  batch_size: 32
  buffer_size: 512             # replay memory ~ 2 x buffer_size x H x W bytes (0.4 GB at 640 px)
  learning_starts: 128

pipeline:
  difficulty: hard             # vo-data synth --difficulty (Data_hard trajectories)
  size: 640                    # px, the paper's TartanAirV2 resolution (runtime budget binds only there)
  frames: 30                   # per trajectory at 10 Hz (3 s; 60 at 20 Hz, 120 at 40 Hz)
  train_envs: 4                # HardTrain00..03, one trajectory each
  test_envs: 3                 # HardTest00..02 (seed + 1000: scenes no training env shares)
  seed: 0
  rates_hz: [10, 20, 40]
  s: [1, 3]
  sections: {1: s1, 3: s3}     # config section of the PPO runs at each s
  rl_seeds: [0, 1, 2]
  pretrain_steps: 1500
  # PSO per s, raised until it is within 0.5 % of the training grid's best static (issue 14):
  pso:
    1: {budget: 40, particles: 8}      # +2.4 % over the grid's best at s = 1 (headroom_train)
    # s = 3, against the grid without RANSAC 0: 40 evaluations gave -18.9 %, 120 -0.56 %, 200 the
    # same (12 particles collapse on FAST 0); 24 particles x 10 generations find FAST 15, patch
    # 17, RANSAC 0: +2.57 % (+1.31 % against the grid with RANSAC 0, the 12-particle one -1.77 %)
    3: {budget: 240, particles: 24}
  # PPO starts at PSO's setting of its s ('' = SB3's start, the action space's centre: at s = 3 the
  # first run's policies never left its expensive centre in 20 480 transitions, docs/experiment.md)
  rl_init: pso
  headroom_grid: ""            # test split: "" = vo-rl headroom's default 150-point grid
  # training split (PSO's check): 5 x 3 x 4 = 60 points, 0.4 of the default's cost
  headroom_train_grid: "10,20,40,80,160:11,15,21:0,0.99,2.01,3.0"
  headroom_rates_hz: [20]      # the goal is stated at 20 Hz
  workers: 2
  data_dir: data/experiment
  runs_dir: runs/experiment
  results_dir: results/experiment

pipeline_tiny:
  difficulty: hard
  size: 64
  frames: 8
  train_envs: 1
  test_envs: 1
  rates_hz: [10, 20]
  sections: {1: tiny_s1, 3: tiny_s3}
  rl_seeds: [0]
  pretrain_steps: 40
  pso: {budget: 4, particles: 2}
  headroom_grid: "20,60:7,15:1.0"
  headroom_train_grid: "20,60:7,15:1.0"
  headroom_rates_hz: [20]
  data_dir: data/experiment_tiny
  runs_dir: runs/experiment_tiny
  results_dir: results/experiment_tiny

# Documentation only (nothing reads it): the paper's full-scale protocol and what it would cost
# here, projected from measured per-update costs (docs/experiment.md).
paper:
  data: "TartanAirV2 Data_hard, 640 x 640 px; 68000 training frames (one sequence per training
    environment); 10, 20, 40 Hz; regime streams nominal / blur / blur_noise"
  pretrain: {steps: 20000, batch_size: 64, buffer_size: 2048}
  train: {total_steps: 50000000, n_envs: 256, n_steps: 128, batch_size: 2048, seeds: 3, s: [1, 3]}
  pso: {budget: 120, particles: 12, split: train}
  projected_cost: "6 PPO runs x 5e7 transitions = 3e8 transitions; at about 31 ms per 640 px
    transition per core (measured for one play, docs/experiment.md) that is about 54 days on 2
    cores: the paper's 256 parallel environments need a many-core host. The pipeline: size above
    ran in 91 min on 2 cores (pretrain 47 min, PPO 6 x 5.5 min, PSO 2 x 10 min; docs/experiment.md)"
