"""``python -m startracker_align.benchmarks``: the accuracy benchmark (as ``startracker-align
bench``)."""

import sys

from startracker_align.benchmarks.accuracy import main

sys.exit(main())
