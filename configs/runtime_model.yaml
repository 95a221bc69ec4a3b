# Frontend runtime model (seed paper, Table II), loaded by vo_rl.scoring.runtime_model.RuntimeModelConfig.
# tau_update = tau_c + nu1 n_klt + nu2 w^2 + nu3 n_klt w^2 + nu4 n_ransac + nu5 N_ransac + nu6 n_ransac N_ransac
# `vo-rl calibrate-runtime STORE --out configs/runtime_model.local.yaml` writes the same keys for this machine.
runtime_model:
  tau_c_us: 187.9201   # us, constant overhead per update
  nu1: 0.0731          # us / KLT iteration
  nu2: 0.0166          # us / px^2 (patch size squared)
  nu3: 0.0010          # us / (iteration px^2)
  nu4: 2.4456          # us / RANSAC iteration
  nu5: 0.1042          # us / correspondence
  nu6: 0.0050          # us / (iteration correspondence)
  beta0: 10.0          # slowdown from the coefficients' platform to the target (Jetson TX2)
  platform: "AMD Ryzen 9 9950X3D (seed paper, Table II)"
