"""``python -m directfusion``: the same as the ``directfusion`` command."""

import sys

from directfusion.cli.app import main

sys.exit(main())
