"""UAV: latency-weighted particle filter, search policies, Gymnasium env, PPO."""
