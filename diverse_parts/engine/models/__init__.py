"""Learned models of the method, as plain torch.nn.Modules with dataclass configs."""
