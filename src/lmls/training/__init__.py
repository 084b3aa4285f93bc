"""Training: sampler, losses, feature cache, trainer, checkpoints."""
