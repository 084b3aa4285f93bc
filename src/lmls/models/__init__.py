"""Pure nn.Modules: encoder (trunk + head), dynamics F, gripper classifier G, the baselines' networks; reading
checkpoints."""
