schema: directfusion.board/1
type: checkerboard
name: checkerboard-14x9-15mm
inner_corners: {cols: 14, rows: 9}
square_m: 0.015
notes: A4 board (225 x 150 mm of squares, 126 corners) for close-range RGB-D calibration.
