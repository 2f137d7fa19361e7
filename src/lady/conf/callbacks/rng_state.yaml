# Python / NumPy / torch RNG states in every checkpoint, restored on resume.
rng_state:
  _target_: lady.lit.callbacks.RNGStateCheckpoint
