"""``python -m bayes_cf`` is the ``bayes-cf`` command."""

import sys

from bayes_cf.cli import main

sys.exit(main())
