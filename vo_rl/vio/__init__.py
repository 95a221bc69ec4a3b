"""A monocular-inertial VIO (GTSAM) fed by the KLT frontend, on camera + IMU store sequences.

:mod:`vo_rl.vio.estimator` is the smoother, :mod:`vo_rl.vio.init_motion` its initialisation from
motion, :mod:`vo_rl.vio.policy` what picks the frontend's parameters (fixed, or an RL run every four
updates), :mod:`vo_rl.vio.run` runs frontend + VIO over a store sequence and scores it (ATE,
frontend runtime, feature starvation); ``vo-rl vio`` / ``vo-rl evaluate-vio`` are its CLI.
"""
