# OpenVINS TrackKLT preset: euroc_mav
# (rpng/open_vins config/*/estimator_config.yaml; monocular: all num_pts on the one camera).
# Load with vo_rl.frontend.load_frontend_preset(path) -> (FrontendConfig, FrontendParams).
frontend:
  num_pts: 200
  grid_x: 5
  grid_y: 5
  min_px_dist: 10
  border_px: 10
  pyr_levels: 5          # OpenCV maxLevel (6 images)
  klt_max_iter: 30
  klt_eps: 0.01
  klt_min_eig: 1.0e-4
  ransac_confidence: 0.999
  ransac_max_iter: 1000
  ransac_min_points: 10
  ransac_seed: -1        # OpenCV's fixed RNG state
  histogram: histogram   # none | histogram | clahe
  clahe_clip_limit: 10.0
  clahe_tiles: 8
  subpix_half_win: 5
  subpix_max_iter: 20
  subpix_eps: 0.001
# The dataset's fixed per-frame knobs (what a static baseline runs with).
params:
  fast_threshold: 20
  patch_size: 15         # OpenVINS win_size 15x15
  ransac_px: 2.0         # OpenVINS: 2.0 / max(fx, fy) on normalised coordinates
