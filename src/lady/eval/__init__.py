"""Open-loop evaluation (``python -m lady.evaluate``): history-length ablation, Best-of-N, per-scenario scores."""
