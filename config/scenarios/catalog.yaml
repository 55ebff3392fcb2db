# Real sky: stars of the bundled Yale Bright Star Catalogue (BSC5) seen through the paper's
# two-tracker geometry while the spacecraft turns once per orbit.
# Keys, units and ranges: startracker_align/core/simulator.py (module docstring).
name: catalog
description: >
  Paper geometry (st2 turned 66 deg about body x) on the real sky: BSC5 stars with V <= 6.0
  in an 8.5 deg half-angle field, the 10 brightest per tracker, isotropic tangent-plane noise
  0.5 arcsec per axis (no bias), orbit-rate rotation about body y (5400 s period), 10 Hz.

rate_hz: 10.0
seed: 1
source: catalog
fov_half_angle_deg: 8.5
stars_per_frame: 10
magnitude_limit: 6.0
noise_model: isotropic
noise_sigma_arcsec: 0.5            # per tangent axis
attitude_error_bias_arcsec: [-5.0, 5.0, -5.0]
attitude_error_sigma_arcsec: [45.0, 45.0, 6.0]
misid_rate_per_exposure: 0.0
profile: orbit
profile_initial_xyzw: [0.0, 0.0, 0.0, 1.0]
profile_axis_body: [0.0, 1.0, 0.0]  # orbit normal along body y (pitch axis)
orbit_period_s: 5400.0
sun_direction_icrf: [1.0, 0.0, 0.0]
sun_exclusion_deg: 0.0             # off; e.g. 30.0 blinds a tracker looking near the Sun

trackers:
  - tracker_name: st1
    mounting_xyzw: [0.0, 0.0, 0.0, 1.0]
    true_misalignment_rotvec_arcsec: [0.0, 0.0, 0.0]
  - tracker_name: st2
    mounting_xyzw: [0.5446390350150271, 0.0, 0.0, 0.838670567945424]   # 66 deg about body x
    true_misalignment_rotvec_arcsec: [-60.0, 30.0, -90.0]             # theta = -epsilon_paper
