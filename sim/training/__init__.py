"""Training the residual policies: PPO on the batched simulator (default recipe), SAC (the paper's)."""
