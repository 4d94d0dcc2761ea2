"""`python -m errxfer.services.cli`: the `errxfer` command (as `python -m errxfer`)."""

import sys

from errxfer.services.cli import main

sys.exit(main())
