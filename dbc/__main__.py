"""``python -m dbc``: the bus contract's self-check."""

import sys

from dbc.selfcheck import main

sys.exit(main())
