"""docs/parameters.md is generated from the parameter tables and must be current."""

from pathlib import Path

from startracker_align.core.config import GLOBAL_PARAMETERS, TRACKER_PARAMETERS
from startracker_align.core.parameter_docs import DOCS_PATH, REGENERATE, parameters_document
from startracker_align.core.simulator import SIMULATOR_NODE_PARAMETERS

REPO = Path(__file__).resolve().parent.parent


def test_committed_parameters_md_is_current():
    committed = (REPO / DOCS_PATH).read_text(encoding="utf-8")
    assert committed == parameters_document(), (
        f"{DOCS_PATH} is stale: a parameter table changed. Regenerate it with\n    {REGENERATE}"
    )


def test_every_row_of_every_table_is_in_the_document():
    doc = parameters_document()
    for spec in GLOBAL_PARAMETERS + SIMULATOR_NODE_PARAMETERS:
        assert f"| `{spec.name}` | {spec.unit or '-'} | {spec.default_text()} |" in doc, spec.name
    for spec in TRACKER_PARAMETERS:
        assert f"| `<name>.{spec.name}` |" in doc, spec.name
    # one reference value: the row of initial_bound_arcmin, rendered in full
    assert ("| `initial_bound_arcmin` | arcmin | 30 | (0, 600] | no | "
            "radius of the initial ball P0 = r^2 I |") in doc
