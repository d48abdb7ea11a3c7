"""Simulated NICOL-like rig (pybullet, DIRECT mode, TinyRenderer): scenes, rendering and ground truth."""
