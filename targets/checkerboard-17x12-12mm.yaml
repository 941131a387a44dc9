schema: directfusion.board/1
type: checkerboard
name: checkerboard-17x12-12mm
inner_corners: {cols: 17, rows: 12}
square_m: 0.012
notes: Dense A4 board (216 x 156 mm of squares, 204 corners) for close-range (0.3-0.6 m) RGB-D rigs; the synthetic D415 of fixtures/boards.py uses it.
