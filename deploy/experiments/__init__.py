"""Experiments that reproduce the paper's figures, and PPO training for the UAV."""
