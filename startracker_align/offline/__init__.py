"""Offline tools: ``process`` (bag -> estimate, the node's code path) and ``simulate``
(scenario -> bag)."""
