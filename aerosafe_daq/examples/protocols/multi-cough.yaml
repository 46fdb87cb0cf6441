# Three coughs a minute apart, as the paper's multi-cough comparison: the purifier at the
# corner outlet against the live policy, with the AC off and on.
name: multi-cough
description: three coughs 60 s apart; fixed corner vs live policy
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
seed: 13
defaults:
  baseline: 2 min
  record: 20 min
  settle: {until: baseline, within: 3 ug/m3, hold: 30 s, timeout: 25 min}
  cough: {count: 3, interval: 60 s, duration: 0.95 s, fog: 3 s}
trials:
  - sweep:
      cough_cell: [[1, 1], [2, 1], [0, 2]]
      purifier: [{cell: [0, 0], fan: 3}, {cell: policy, fan: 3}]
      ac: [{power: off}, {power: on, fan: low}]
      orientation: N
    repeats: 2
    order: {blocked: ac}
