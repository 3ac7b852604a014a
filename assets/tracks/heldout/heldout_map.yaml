image: heldout_map.png
mode: trinary
resolution: 0.05
origin: [-18.20, -3.70, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.25
