# The paper's data collection: every cell and orientation with the AC off and at each fan
# speed and the purifier off; then the purifier at each other cell with the AC on low.
name: grid-sweep
description: every cell x orientation x AC setting, then every purifier cell
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
seed: 7
defaults:
  baseline: 2 min
  record: 15 min
  settle: {until: baseline, within: 3 ug/m3, hold: 30 s, timeout: 20 min}
  cough: {count: 1, interval: 60 s, duration: 0.95 s, fog: 3 s}
trials:
  - sweep:
      ac: [{power: off}, {power: on, fan: low}, {power: on, fan: high}]
      cough_cell: all
      orientation: all
    order: {blocked: ac}          # the AC changes least often; shuffled within each setting
  - sweep:
      cough_cell: all
      orientation: all
      purifier: {cell: all, fan: 3}   # every accessible cell but the cougher's
      ac: {power: on, fan: low}
    order: shuffled
