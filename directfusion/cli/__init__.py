"""The ``directfusion`` command line: one module per command, registered in :mod:`directfusion.cli.app`."""
