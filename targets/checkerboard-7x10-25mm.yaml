schema: directfusion.board/1
type: checkerboard
name: checkerboard-7x10-25mm
inner_corners: {cols: 7, rows: 10}
square_m: 0.025
notes: The board of the RealSense D435i checkerboard set (../shared/data/realsense_d435i_checkerboard); 200 x 275 mm, A4 portrait.
