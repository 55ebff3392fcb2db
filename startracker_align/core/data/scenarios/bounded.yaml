# paper.yaml geometry with bounded errors: the guaranteed-estimation assumption holds exactly.
# Keys, units and ranges: startracker_align/core/simulator.py (module docstring).
name: bounded
description: >
  The paper geometry with each measured star vector off its true direction by at most
  3 arcsec (uniform in the tangent disk of radius 0.999 x 3 arcsec), no biases, e0 = 0.

# scenario-level values (a tracker entry may repeat a key; its own value wins)
rate_hz: 10.0
seed: 1
source: paper
fov_half_angle_deg: 8.5            # the paper's 17 deg full field (its a2 = pi/(180*17) is a typo)
noise_model: bounded_uniform
noise_bound_arcsec: 3.0            # = the alignment node's measurement_bound_arcsec
bias_azimuth_arcsec: 0.0           # not used by bounded_uniform; 0 to say "no bias"
bias_off_axis_arcsec: 0.0
attitude_error_bias_arcsec: [0.0, 0.0, 0.0]     # e0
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
    stars_per_frame: 10
