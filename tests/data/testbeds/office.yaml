# A real office of REFERENCE.md section 7: 3.2 x 2.6 x 3.2 m (26.6 m3), six SPS30s, a
# standing mannequin releasing fog, the AC's fan off, low, medium or high. Sensors at desk
# height.
name: office
description: 26.6 m3 office with six SPS30s and a ceiling AC
room: {size_m: [3.2, 2.6, 3.2]}
grid: {rows: 2, cols: 3}
sensors:
  - {id: s00, cell: [0, 0], height_m: 1.0}
  - {id: s01, cell: [0, 1], height_m: 1.0}
  - {id: s02, cell: [0, 2], height_m: 1.0}
  - {id: s10, cell: [1, 0], height_m: 1.0}
  - {id: s11, cell: [1, 1], height_m: 1.0}
  - {id: s12, cell: [1, 2], height_m: 1.0}
ac:
  name: wall-ac
  fans: {low: 250 m3/h, medium: 400 m3/h, high: 550 m3/h}
  outlet_m2: 0.05
  locations:
    north-wall: {position_m: [1.6, 2.5, 2.6], direction: S}
leakage: 0.5 /h
agents:
  cougher: {home: [0, 1], heading: N}
  purifier: {home: [0, 0]}
