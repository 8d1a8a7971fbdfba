"""``python -m riskmpc``: the ``riskmpc`` command line."""

import sys

from riskmpc.evaluation.cli import main

sys.exit(main())
