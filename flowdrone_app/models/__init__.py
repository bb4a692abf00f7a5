"""Models: the residual policy networks (numpy inference; torch only for training)."""
