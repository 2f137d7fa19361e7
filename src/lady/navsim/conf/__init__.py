"""Hydra configs for NAVSIM's own scripts (``hydra.searchpath`` entry ``pkg://lady.navsim.conf``)."""
