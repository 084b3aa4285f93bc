"""Training: one TrainingRun around each method's step (LMLS, BC, IBC, IQL, pre-training), their configs and
presets, losses, trunk features, checkpoints and data-parallel runs."""
