"""Calibration targets: board definition files (``*.yaml``, schema ``directfusion.board/1``) and
printable boards (``*-A4.svg``, made with ``directfusion target``).

Load a board by file name stem with :func:`directfusion.calib.load_board` (e.g.
``load_board("checkerboard-9x6-25mm")``).
"""
