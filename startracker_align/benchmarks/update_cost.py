"""Cost of one scalar observer update (µs): the hot loop both benchmarks report."""

from __future__ import annotations

import time

import numpy as np

from startracker_align.core import observers as obs


def scalar_update_cost_us(repeats: int = 20000) -> dict[str, float]:
    """Time of one scalar update of each observer (µs), on a typical mid-run state."""
    rng = np.random.default_rng(0)
    p = np.diag([3e-8, 2e-9, 5e-10])
    c = np.zeros(3)
    hs = rng.normal(size=(repeats, 3))
    ys = rng.normal(size=repeats) * 1e-5
    out = {}
    pl, cl = p.tolist(), c.tolist()
    for name, fn in (("guaranteed_step (hot loop, floats)",
                      lambda h, y: obs.guaranteed_step(cl, pl, h.tolist(), float(y), 3e-5)),
                     ("guaranteed_update (numpy API)",
                      lambda h, y: obs.guaranteed_update(c, p, h, y, 3e-5)),
                     ("paper_update", lambda h, y: obs.paper_update(c, p, h, y, 3e-5, 3e-5))):
        t0 = time.perf_counter()
        for h, y in zip(hs, ys):
            fn(h, y)
        out[name] = (time.perf_counter() - t0) / repeats * 1e6
    return out
