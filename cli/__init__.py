"""`occupancy`: the command line, on top of the core, export, training, simulation and the service."""

from occupancy_cli.main import main

__all__ = ["main"]
