method: PSO
params:
  fast_threshold: 0
  patch_size: 17
  ransac_px: 0.0
action:
- -1.0
- -0.20537403740978535
- -1.0
reward: 1.5485982253385004
initial_swarm:
  best_reward: 1.0854222607598243
  mean_reward: -2.2607358754893156
s: 3.0
budget: 240
particles: 24
seed: 0
data:
- /work/exp12/data/exp12/store_10hz.zarr
- /work/exp12/data/exp12/store_20hz.zarr
- /work/exp12/data/exp12/store_40hz.zarr
split: train
trajectories:
- /work/exp12/data/exp12/store_10hz.zarr::HardTrain00/Data_hard/P000
- /work/exp12/data/exp12/store_10hz.zarr::HardTrain01/Data_hard/P000
- /work/exp12/data/exp12/store_10hz.zarr::HardTrain02/Data_hard/P000
- /work/exp12/data/exp12/store_10hz.zarr::HardTrain03/Data_hard/P000
- /work/exp12/data/exp12/store_10hz.zarr::HardTrain04/Data_hard/P000
- /work/exp12/data/exp12/store_10hz.zarr::HardTrain05/Data_hard/P000
- /work/exp12/data/exp12/store_10hz.zarr::HardTrain06/Data_hard/P000
- /work/exp12/data/exp12/store_10hz.zarr::HardTrain07/Data_hard/P000
- /work/exp12/data/exp12/store_10hz.zarr::HardTrain08/Data_hard/P000
- /work/exp12/data/exp12/store_10hz.zarr::HardTrain09/Data_hard/P000
- /work/exp12/data/exp12/store_10hz.zarr::HardTrain10/Data_hard/P000
- /work/exp12/data/exp12/store_10hz.zarr::HardTrain11/Data_hard/P000
- /work/exp12/data/exp12/store_20hz.zarr::HardTrain00/Data_hard/P000
- /work/exp12/data/exp12/store_20hz.zarr::HardTrain01/Data_hard/P000
- /work/exp12/data/exp12/store_20hz.zarr::HardTrain02/Data_hard/P000
- /work/exp12/data/exp12/store_20hz.zarr::HardTrain03/Data_hard/P000
- /work/exp12/data/exp12/store_20hz.zarr::HardTrain04/Data_hard/P000
- /work/exp12/data/exp12/store_20hz.zarr::HardTrain05/Data_hard/P000
- /work/exp12/data/exp12/store_20hz.zarr::HardTrain06/Data_hard/P000
- /work/exp12/data/exp12/store_20hz.zarr::HardTrain07/Data_hard/P000
- /work/exp12/data/exp12/store_20hz.zarr::HardTrain08/Data_hard/P000
- /work/exp12/data/exp12/store_20hz.zarr::HardTrain09/Data_hard/P000
- /work/exp12/data/exp12/store_20hz.zarr::HardTrain10/Data_hard/P000
- /work/exp12/data/exp12/store_20hz.zarr::HardTrain11/Data_hard/P000
- /work/exp12/data/exp12/store_40hz.zarr::HardTrain00/Data_hard/P000
- /work/exp12/data/exp12/store_40hz.zarr::HardTrain01/Data_hard/P000
- /work/exp12/data/exp12/store_40hz.zarr::HardTrain02/Data_hard/P000
- /work/exp12/data/exp12/store_40hz.zarr::HardTrain03/Data_hard/P000
- /work/exp12/data/exp12/store_40hz.zarr::HardTrain04/Data_hard/P000
- /work/exp12/data/exp12/store_40hz.zarr::HardTrain05/Data_hard/P000
- /work/exp12/data/exp12/store_40hz.zarr::HardTrain06/Data_hard/P000
- /work/exp12/data/exp12/store_40hz.zarr::HardTrain07/Data_hard/P000
- /work/exp12/data/exp12/store_40hz.zarr::HardTrain08/Data_hard/P000
- /work/exp12/data/exp12/store_40hz.zarr::HardTrain09/Data_hard/P000
- /work/exp12/data/exp12/store_40hz.zarr::HardTrain10/Data_hard/P000
- /work/exp12/data/exp12/store_40hz.zarr::HardTrain11/Data_hard/P000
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
data_fingerprint: c34e24272b8c00a60233c93a96883a4a5117f84571cb0ed996c87707c7545a6f
workers: 2
evaluations_unique: 152
evaluations_replayed: 0
journal: results/exp12/pso_s3.evaluations/500c9834cf9deeda.jsonl
n_frames: 2472
config: configs/experiment.yaml:s3
optimizer: nevergrad 1.0.12 ConfiguredPSO(omega=0.7213, phip=1.1931, phig=1.1931)
producer: vo-adapt 0.1.0
