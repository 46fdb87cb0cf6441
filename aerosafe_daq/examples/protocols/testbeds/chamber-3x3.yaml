# The paper's chamber: a room walled off with plastic sheeting, its floor a 3 x 3 grid of
# cells the two rovers stand on. Frame: x east along the columns, y north along the rows,
# z up, metres from the floor's south-west corner; cell [row, col] has row 0 at the south
# wall and col 0 at the west wall (so heading N is +y).
name: chamber-3x3
description: 3 x 3 grid chamber with nine SPS30s, a portable AC and two corner outlets
room:
  size_m: [3.0, 3.0, 2.4]
grid: {rows: 3, cols: 3}

# One SPS30 above the centre of every cell, named pm-<row><col>.
sensors:
  - {id: pm-00, cell: [0, 0], height_m: 1.0}
  - {id: pm-01, cell: [0, 1], height_m: 1.0}
  - {id: pm-02, cell: [0, 2], height_m: 1.0}
  - {id: pm-10, cell: [1, 0], height_m: 1.0}
  - {id: pm-11, cell: [1, 1], height_m: 1.0}
  - {id: pm-12, cell: [1, 2], height_m: 1.0}
  - {id: pm-20, cell: [2, 0], height_m: 1.0}
  - {id: pm-21, cell: [2, 1], height_m: 1.0}
  - {id: pm-22, cell: [2, 2], height_m: 1.0}

# Portable AC unit recirculating the chamber's air; its hose vents a little outside.
ac:
  name: portable-ac
  fans: {low: 250 m3/h, high: 400 m3/h}
  outlet_m2: 0.04
  locations:
    north: {position_m: [1.5, 2.85, 0.75], direction: S}
    east: {position_m: [2.85, 1.5, 0.75], direction: W}
  location: north
exhaust: {flow: 10 m3/h, position_m: [1.5, 3.0, 2.2]}
leakage: 0.2 /h

# Wall sockets the purifier can plug into: the fixed-corner placement of the paper.
outlets:
  - {name: south-west, cell: [0, 0]}
  - {name: north-east, cell: [2, 2]}

# The base layout: a chair and a garbage bin, both off the cell centres.
furniture:
  - {name: chair, min_m: [0.05, 2.55, 0.0], max_m: [0.45, 2.95, 0.9]}
  - {name: garbage-bin, min_m: [2.65, 0.05, 0.0], max_m: [2.95, 0.35, 0.6]}

# Added for the adaptation study: two chairs, a large cardboard box and a file cabinet.
# The box stands on cell [1, 0] and the cabinet on cell [1, 2].
layouts:
  furnished:
    - {name: chair-2, min_m: [1.05, 2.55, 0.0], max_m: [1.45, 2.95, 0.9]}
    - {name: chair-3, min_m: [2.55, 2.55, 0.0], max_m: [2.95, 2.95, 0.9]}
    - {name: cardboard-box, min_m: [0.2, 1.2, 0.0], max_m: [0.8, 1.8, 0.6]}
    - {name: file-cabinet, min_m: [2.3, 1.25, 0.0], max_m: [2.95, 1.75, 1.3]}

accessible: all

# Where each rover waits before the first trial.
agents:
  cougher: {home: [0, 2], heading: N}
  purifier: {home: [0, 0], heading: N}

# 4-microphone array (ReSpeaker-like, 32 mm radius) at the ceiling centre.
microphone: {position_m: [1.5, 1.5, 2.35], radius_m: 0.032, channels: 4}
