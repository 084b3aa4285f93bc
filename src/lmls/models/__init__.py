"""Pure nn.Modules: encoder (trunk + head), dynamics F, gripper classifier G."""
