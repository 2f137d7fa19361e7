"""Open-loop evaluation (``python -m lady.evaluate``): history lengths, Best-of-N, per-scenario scores."""
