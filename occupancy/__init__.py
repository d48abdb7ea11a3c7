"""workspace-occupancy: world-frame generalizable NeRF occupancy for robot workspaces."""

__version__ = "0.1.0"
