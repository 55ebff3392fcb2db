# paper.yaml with a misalignment that varies over a tenth of an orbit (540 s), 10x faster: the thermal case of issue 10.
# Keys, units and ranges: startracker_align/core/simulator.py (module docstring).
name: thermal_fast
description: >
  The paper scenario (geometry, noise, biases, attitude errors, 10 Hz) with the misalignment
  of st2 varying in time: constant part epsilon_paper = (1, -0.5, 1.5) arcmin plus a per-axis
  sinusoid of amplitude (4, 3, 5) arcsec and period 540 s (thermal deformation over
  a tenth of an orbit (540 s), 10x faster); largest rate 2 pi 5 / 540 = 0.0582 arcsec/s.

# scenario-level values (a tracker entry may repeat a key; its own value wins)
rate_hz: 10.0
seed: 1
source: paper
fov_half_angle_deg: 8.5            # the paper's 17 deg full field (its a2 = pi/(180*17) is a typo)
noise_model: polar_angles
noise_sigma_arcsec: 0.5            # k = pi / (180 * 3600 * 2)
bias_azimuth_arcsec: 1.0           # delta-alpha0
bias_off_axis_arcsec: 1.0          # delta-beta0
attitude_error_bias_arcsec: [-5.0, 5.0, -5.0]   # e0
attitude_error_sigma_arcsec: [45.0, 45.0, 6.0]  # ke
misid_rate_per_exposure: 0.0
profile: inertial
profile_initial_xyzw: [0.0, 0.0, 0.0, 1.0]

trackers:
  - tracker_name: st1
    mounting_xyzw: [0.0, 0.0, 0.0, 1.0]
    true_misalignment_rotvec_arcsec: [0.0, 0.0, 0.0]
    stars_per_frame: 5
  - tracker_name: st2
    # 66 deg about body x: (sin 33 deg, 0, 0, cos 33 deg); boresight 66 deg from st1's
    mounting_xyzw: [0.5446390350150271, 0.0, 0.0, 0.838670567945424]
    # theta = -epsilon_paper: the contract's misalignment theta (R(q_rel) = Exp(theta) R(q_nom),
    # docs/interfaces.md) is minus the paper's epsilon = (1, -0.5, 1.5) arcmin; with st1 at
    # identity, theta equals this body-frame rotation.
    true_misalignment_rotvec_arcsec: [-60.0, 30.0, -90.0]
    misalignment_amplitude_arcsec: [4.0, 3.0, 5.0]   # thermal sinusoid, body frame
    misalignment_period_s: 540.0
    stars_per_frame: 10
