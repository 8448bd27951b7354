# The study of `python -m sensorless_impedance.benchmarks.sweep`: sixteen trials of 10 s (the
# short end of a robustness study's runs), run with 1 and then 2 workers to measure how the
# trials per hour scale with the workers. A study's fixed costs (the engine's start, each
# worker's first imports, the table and figures at the end) are a small part of a study of this
# size, as of the longer studies users run.
scenario: push_hold
duration: 10.0  # [s]
seeds: [0, 1, 2, 3]
grid:
  ekf_observer.process_noise_tau_ext: [3.0e-4, 8.0e-4, 3.0e-3, 1.0e-2]  # [Nm^2] per step
