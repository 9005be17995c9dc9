"""CAN frames: the DBCs (ddarm.dbc, ddarm_fd.dbc) and their codec (frames), and the links' bus
load (load)."""
