# A closed-loop study: the translational stiffness of the impedance against the EKF's tau_ext
# random walk, on the push_hold scenario, three measurement-noise seeds each (3 x 2 x 3 = 18
# trials). Run it with
#   sensorless-impedance sweep config/studies/stiffness_noise.yaml --out results/sweep
# Keys of `grid` are section.name as in config/panda.yaml; a number given for a vector
# parameter sets every entry.
scenario: push_hold
duration: 6.0  # [s]
seeds: [0, 1, 2]
grid:
  impedance_controller.stiffness:  # [N/m x3, Nm/rad x3]
    - [1000.0, 1000.0, 1000.0, 100.0, 100.0, 100.0]
    - [2000.0, 2000.0, 2000.0, 100.0, 100.0, 100.0]
    - [4000.0, 4000.0, 4000.0, 100.0, 100.0, 100.0]
  ekf_observer.process_noise_tau_ext: [3.0e-4, 3.0e-3]  # [Nm^2] per step, every joint
