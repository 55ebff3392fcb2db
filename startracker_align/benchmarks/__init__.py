"""Benchmarks anyone can rerun: ``accuracy`` (estimators against each other, the Cramér–Rao bound
and the bias floor), ``throughput`` (bag simulate/process rates), ``update_cost`` (the scalar
observer step). ``python -m startracker_align.benchmarks`` runs the accuracy benchmark."""
