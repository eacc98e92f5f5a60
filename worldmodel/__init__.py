"""Networks, losses, training loops, sampling, metrics and checkpoints. Never touches the database or HTTP."""
