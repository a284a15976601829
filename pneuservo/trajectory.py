"""Reference trajectories: x_d(t) and the derivatives the control laws need."""
