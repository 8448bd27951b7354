# The study of `python -m sensorless_impedance.benchmarks.sweep`: eight short trials, run with
# 1 and then 2 workers to measure how the trials per hour scale with the workers.
scenario: push_hold
duration: 2.0  # [s]
seeds: [0, 1]
grid:
  ekf_observer.process_noise_tau_ext: [3.0e-4, 8.0e-4, 3.0e-3, 1.0e-2]  # [Nm^2] per step
