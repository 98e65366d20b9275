"""Contextual visual mapping: keep the keyframes a robot needs, densely where the task needs them."""

__version__ = "0.1.0"
