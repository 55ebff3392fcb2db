# star_tracker_sim parameters: three-tracker test, tracker st3 (with st1/st2.yaml).
# Equal, key by key, to tracker st3 of startracker_align/core/data/scenarios/paper_3trackers.yaml
# (test/test_simulator.py checks it). Keys, units, ranges: core/simulator.py docstring.
/**:
  ros__parameters:
    tracker_name: st3
    rate_hz: 10.0                                   # Hz; stamp_ns = k * round(1e9 / rate_hz)
    start_index: 0                                  # first exposure index k
    seed: 1                                         # same for all trackers of a scenario
    source: paper                                   # paper | catalog
    # 66 deg about body y
    mounting_xyzw: [0.0, 0.5446390350150271, 0.0, 0.838670567945424]
    # arcsec, body frame: R_act = Exp(phi) R_design
    true_misalignment_rotvec_arcsec: [40.0, -20.0, 70.0]
    fov_half_angle_deg: 8.5                         # deg, circular field half-angle
    stars_per_frame: 10                             # paper: exactly; catalog: at most
    magnitude_limit: 6.0                            # mag, catalog source only
    noise_model: polar_angles                       # polar_angles | isotropic | bounded_uniform
    noise_sigma_arcsec: 0.5                         # arcsec, sigma of each polar-angle error
    bias_azimuth_arcsec: 1.0                        # arcsec, delta-alpha0
    bias_off_axis_arcsec: 1.0                       # arcsec, delta-beta0
    noise_bound_arcsec: 3.0                         # arcsec, bounded_uniform only
    attitude_error_bias_arcsec: [-5.0, 5.0, -5.0]   # arcsec, e0 (tracker frame)
    attitude_error_sigma_arcsec: [45.0, 45.0, 6.0]  # arcsec, ke
    misid_rate_per_exposure: 0.0                    # probability per exposure
    profile: inertial                               # inertial | slew | orbit
    profile_initial_xyzw: [0.0, 0.0, 0.0, 1.0]      # body in icrf at t = 0, x y z w
    profile_axis_body: [0.0, 0.0, 1.0]              # slew / orbit axis, body frame
    profile_rate_deg_s: 0.0                         # deg/s, slew only
    orbit_period_s: 5400.0                          # s, orbit only
    sun_direction_icrf: [1.0, 0.0, 0.0]             # unit vector, icrf
    sun_exclusion_deg: 0.0                          # deg, 0 = off
