# Drawn on a terminal only: to a file or pipe (a job log) its redraws would fill the log with escape
# sequences, so there it is off (refresh_rate 0); the loggers keep the numbers.
progress_bar:
  _target_: lightning.pytorch.callbacks.TQDMProgressBar
  refresh_rate: ${lady.on_terminal:5,0}
