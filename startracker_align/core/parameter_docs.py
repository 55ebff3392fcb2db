"""``docs/parameters.md``, generated from the parameter tables (never edited by hand).

Regenerate after changing a table row::

    python -m startracker_align.core.parameter_docs --write docs/parameters.md

``test/test_parameter_docs.py`` fails while the committed file differs from
:func:`parameters_document`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import GLOBAL_PARAMETERS, NODE_ONLY_PARAMETERS, TRACKER_PARAMETERS
from .names import TRACKER_NAME_PATTERN
from .parameters import ROS_PARAMETER_PREFIXES, ROS_PARAMETERS, parameters_markdown
from .simulator import SIMULATOR_NODE_PARAMETERS

#: Where the generated file lives, relative to the repository root.
DOCS_PATH = "docs/parameters.md"
REGENERATE = f"python -m startracker_align.core.parameter_docs --write {DOCS_PATH}"


def parameters_document() -> str:
    """The full text of ``docs/parameters.md``."""
    ros = ", ".join(f"`{n}`" for n in ROS_PARAMETERS)
    ros += ", " + ", ".join(f"`{p}*`" for p in ROS_PARAMETER_PREFIXES)
    node_only = ", ".join(f"`{n}`" for n in NODE_ONLY_PARAMETERS)
    return "\n".join([
        "# Parameters",
        "",
        "<!-- Generated from the parameter tables (startracker_align/core/config.py,",
        "     startracker_align/core/simulator.py); do not edit. Regenerate with:",
        f"     {REGENERATE} -->",
        "",
        "Each table row is one parameter: its default, unit, valid range or values, whether",
        "it is read-only (a change needs a restart) and its meaning. The same rows give the",
        "nodes' ROS parameter descriptors (`ros2 param describe`), their `--help` and the",
        "offline tools' validation. A parameter file with a name no table knows is refused,",
        "offline and live (exit code 2), naming the nearest known name; ROS's own",
        f"parameters ({ros}) are accepted.",
        "",
        "Ranges are closed unless written with a parenthesis; for a list, the range holds",
        "for each component. Tracker names follow one rule,",
        f"`{TRACKER_NAME_PATTERN}` (a ROS namespace and frame id: `st1`, `st2`, ...).",
        "",
        "## alignment_node (and `startracker-align process --params`)",
        "",
        "Section `alignment_node: ros__parameters:` of a ROS 2 parameter file.",
        "Node-only rows schedule the node; the offline tools check and ignore them:",
        f"{node_only}.",
        "",
        parameters_markdown(GLOBAL_PARAMETERS),
        "",
        "Per tracker `<name>`, for the reference tracker and every aligned tracker",
        "(`<name>.nominal_relative_attitude` for the aligned trackers only):",
        "",
        parameters_markdown(TRACKER_PARAMETERS, "<name>."),
        "",
        "## star_tracker_sim (and the scenario files "
        "`startracker_align/core/data/scenarios/*.yaml`)",
        "",
        "`max_exposures` is the node's own; every other row is a tracker key of a scenario",
        "file too.",
        "",
        parameters_markdown(SIMULATOR_NODE_PARAMETERS),
        "",
    ])


def main(argv: list[str] | None = None) -> int:
    """Print the document, or ``--write PATH`` it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", metavar="PATH", help=f"write the file (e.g. {DOCS_PATH})")
    ns = parser.parse_args(argv)
    text = parameters_document()
    if ns.write:
        Path(ns.write).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
