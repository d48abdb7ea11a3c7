"""workspace-occupancy: world-frame generalizable NeRF occupancy for robot workspaces."""

import os
import sys

__version__ = "0.1.0"

# The engine's stages alternate between thread pools on few cores (torch's OpenMP, onnxruntime's, the compiled
# loops' threads): OpenMP workers that spin-wait after each parallel region (libgomp's default, milliseconds) take
# the cores from the stage that follows. OpenMP reads the policy once, when torch loads it: so only where torch is
# not loaded yet, and never over the user's own setting.
if "torch" not in sys.modules:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
