"""`python -m services.cli`: the `errxfer` command."""

import sys

from services.cli import main

sys.exit(main())
