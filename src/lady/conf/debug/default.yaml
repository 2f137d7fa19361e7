# @package _global_
# Debugging base: one CPU process, no workers, anomaly detection, verbose logs.
task_name: debug
callbacks: null
logger: null
baseline: false
trainer:
  accelerator: cpu
  devices: 1
  detect_anomaly: true
  max_epochs: 1
data:
  num_workers: 0
  pin_memory: false
hydra:
  job_logging:
    root:
      level: DEBUG
