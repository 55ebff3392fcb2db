# alignment_node parameters: the paper scenario (config/st1.yaml + config/st2.yaml,
# startracker_align/core/data/scenarios/paper.yaml). Names, units and ranges: docs/interfaces.md and
# startracker_align/core/config.py; the offline `startracker-align process --params` reads
# this same file.
alignment_node:
  ros__parameters:
    reference_tracker: st1
    trackers: [st2]                        # aligned to the reference, each on its own
    st1.measurement_bound_arcsec: 3.0      # arcsec, bound on one measured star vector's error
    st1.noise_sigma_arcsec: 0.5            # arcsec, 1-sigma of each polar-angle error
    st1.noise_model: polar_angles          # the paper's alpha/beta errors
    st2.measurement_bound_arcsec: 3.0
    st2.noise_sigma_arcsec: 0.5
    st2.noise_model: polar_angles
    # q_nom, x y z w: st2's design mounting, 66 deg about body x, relative to st1 (identity):
    # (sin 33 deg, 0, 0, cos 33 deg)
    st2.nominal_relative_attitude: [0.5446390350150271, 0.0, 0.0, 0.838670567945424]
    initial_bound_arcmin: 30.0             # arcmin, P0 = r^2 I
    pairing: all                           # every cross pair
    estimator: hybrid
