# The sealed chamber of the robwiss-sps30 data (tests/data/robwiss-sps30): 59 x 59 x 72.8 in
# (4.154 m3), one SPS30, a mixing fan, a Levoit Core 400S. The mixing fan is modelled as a
# recirculating unit that filters nothing (the `ac` block).
name: robwiss-chamber
description: 4.154 m3 salt-aerosol test chamber with a mixing fan
room: {size_m: [1.4986, 1.4986, 1.8491]}
grid: {rows: 2, cols: 2}
sensors:
  - {id: sps30, cell: [1, 1], height_m: 0.9}
ac:
  name: mixing-fan
  fans: {on: 600 m3/h}
  filter_efficiency: 0   # a plain fan
  outlet_m2: 0.07
  locations:
    floor: {position_m: [0.3, 0.75, 0.6], direction: E}
leakage: 1.0 /h
agents:
  cougher: {home: [1, 0]}
  purifier: {home: [0, 1]}
