"""``python -m directfusion``: the same as the ``directfusion`` command."""

from directfusion.cli.app import entry

entry()
