# The purifier at every cell under the AC states the grid sweep's purifier trials leave out
# (there the AC runs low at the north wall): the AC off, high at the north wall, and low and
# high at the east wall. Two headings per cough cell (N and S) keep it to 576 trials, about
# 20 min on the simulated testbed; the placement evaluation draws its scenarios from every
# AC state, so the models need the purifier's effect under each.
name: purifier-sweep
description: every purifier cell under the AC off, high, and both fans at the east wall
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
seed: 11
defaults:
  baseline: 2 min
  record: 15 min
  settle: {until: baseline, within: 3 ug/m3, hold: 30 s, timeout: 20 min}
  cough: {count: 1, interval: 60 s, duration: 0.95 s, fog: 3 s}
trials:
  - sweep:
      ac: [{power: off}, {power: on, fan: high, location: north},
           {power: on, fan: low, location: east}, {power: on, fan: high, location: east}]
      cough_cell: all
      orientation: [N, S]
      purifier: {cell: all, fan: 3}
    order: {blocked: ac}
