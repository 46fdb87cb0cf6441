# A first look at the whole pipeline: three short trials on the simulated testbed.
name: quickstart
description: three short trials (cougher alone, with the AC, with the purifier)
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
seed: 1
defaults:
  baseline: 30 s
  record: 6 min
  settle: {until: baseline, within: 3 ug/m3, hold: 10 s, timeout: 2 min}
  cough: {count: 1, duration: 0.95 s, fog: 3 s}
trials:
  - trial: {cough_cell: [1, 1], orientation: N}
  - trial: {cough_cell: [0, 1], orientation: E, ac: {power: on, fan: low}}
  - trial: {cough_cell: [2, 1], orientation: S, purifier: {cell: [0, 1], fan: 3}}
