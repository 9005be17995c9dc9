"""What every role agrees on: the arm (its MJCF in robot/, limits and Table 1: arm), the run's
configuration and the schemes (config), and the trajectory segments (segments)."""
