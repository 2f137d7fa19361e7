"""LADY: linear-attention end-to-end driving planner."""

__version__ = "0.1.0"
