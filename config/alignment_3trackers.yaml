# alignment_node parameters: three trackers (config/st1.yaml, st2.yaml, st3.yaml,
# startracker_align/core/data/scenarios/paper_3trackers.yaml); st2 and st3 each aligned to st1 on its own.
# Names, units and ranges: docs/interfaces.md and startracker_align/core/config.py.
alignment_node:
  ros__parameters:
    reference_tracker: st1
    trackers: [st2, st3]
    st1.measurement_bound_arcsec: 3.0      # arcsec
    st1.noise_sigma_arcsec: 0.5            # arcsec
    st1.noise_model: polar_angles
    st2.measurement_bound_arcsec: 3.0
    st2.noise_sigma_arcsec: 0.5
    st2.noise_model: polar_angles
    # q_nom, x y z w: 66 deg about body x (sin 33 deg, 0, 0, cos 33 deg)
    st2.nominal_relative_attitude: [0.5446390350150271, 0.0, 0.0, 0.838670567945424]
    st3.measurement_bound_arcsec: 3.0
    st3.noise_sigma_arcsec: 0.5
    st3.noise_model: polar_angles
    # q_nom, x y z w: 66 deg about body y (0, sin 33 deg, 0, cos 33 deg)
    st3.nominal_relative_attitude: [0.0, 0.5446390350150271, 0.0, 0.838670567945424]
    initial_bound_arcmin: 30.0             # arcmin, P0 = r^2 I
    pairing: all
    estimator: hybrid
