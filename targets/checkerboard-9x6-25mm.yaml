schema: directfusion.board/1
type: checkerboard
name: checkerboard-9x6-25mm
inner_corners: {cols: 9, rows: 6}
square_m: 0.025
notes: OpenCV's sample size (9x6 inner corners); 250 x 175 mm of squares, fits A4. Printable -A4.svg beside this file.
