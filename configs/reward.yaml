# Reward budget settings, loaded by vo_rl.scoring.reward.RewardConfig (coefficients: configs/runtime_model.yaml).
# D_s = max(0, (s beta0 tau_hat - budget_ms) / budget_ms);  r_comp = -0.5 min(D_s^2, 4)
reward:
  s: 1.0            # constraint multiplier: 1 (nominal Jetson TX2 budget) or 3 (three times tighter)
  budget_ms: 100.0  # B_target on the target hardware, ms
