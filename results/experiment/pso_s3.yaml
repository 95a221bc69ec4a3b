method: PSO
params:
  fast_threshold: 15
  patch_size: 17
  ransac_px: 0.0
action:
- -0.8525360608504216
- -0.24366128554658076
- -1.0
reward: 1.5218994821319327
initial_swarm:
  best_reward: 0.9564064869767533
  mean_reward: -4.03663414791291
s: 3.0
budget: 240
particles: 24
seed: 0
data:
- /work/exp/data/experiment/store_10hz.zarr
- /work/exp/data/experiment/store_20hz.zarr
- /work/exp/data/experiment/store_40hz.zarr
split: train
trajectories:
- /work/exp/data/experiment/store_10hz.zarr::HardTrain00/Data_hard/P000
- /work/exp/data/experiment/store_10hz.zarr::HardTrain01/Data_hard/P000
- /work/exp/data/experiment/store_10hz.zarr::HardTrain02/Data_hard/P000
- /work/exp/data/experiment/store_10hz.zarr::HardTrain03/Data_hard/P000
- /work/exp/data/experiment/store_20hz.zarr::HardTrain00/Data_hard/P000
- /work/exp/data/experiment/store_20hz.zarr::HardTrain01/Data_hard/P000
- /work/exp/data/experiment/store_20hz.zarr::HardTrain02/Data_hard/P000
- /work/exp/data/experiment/store_20hz.zarr::HardTrain03/Data_hard/P000
- /work/exp/data/experiment/store_40hz.zarr::HardTrain00/Data_hard/P000
- /work/exp/data/experiment/store_40hz.zarr::HardTrain01/Data_hard/P000
- /work/exp/data/experiment/store_40hz.zarr::HardTrain02/Data_hard/P000
- /work/exp/data/experiment/store_40hz.zarr::HardTrain03/Data_hard/P000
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
data_fingerprint: 84f85900a94a1d035c2c5354006e08ab864d14bbee829b3ab0d6e6660a6e9603
workers: 2
evaluations_unique: 189
evaluations_replayed: 0
journal: results/experiment/pso_s3.evaluations/0b75aaa13ff762c5.jsonl
n_frames: 824
config: configs/experiment.yaml:s3
optimizer: nevergrad 1.0.12 ConfiguredPSO(omega=0.7213, phip=1.1931, phig=1.1931)
producer: vo-adapt 0.1.0
