# Purifier placement strategies side by side for the same coughs: the fixed corner (an
# outlet), a neighbour of the cough, and the live policy (Algorithm 1 after the cough).
name: placement-compare
description: fixed corner vs neighbour vs live policy, single cough
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
seed: 11
defaults:
  baseline: 2 min
  record: 15 min
  settle: {until: baseline, within: 3 ug/m3, hold: 30 s, timeout: 20 min}
  ac: {power: on, fan: low}
trials:
  - sweep:
      cough_cell: [1, 1]
      orientation: [N, E]
      purifier: [{cell: [0, 0], fan: 3}, {cell: [1, 2], fan: 3}, {cell: policy, fan: 3}]
    repeats: 2
    order: shuffled
  - sweep:
      cough_cell: [2, 0]
      orientation: [S, E]
      purifier: [{cell: [0, 0], fan: 3}, {cell: [2, 1], fan: 3}, {cell: policy, fan: 3}]
    repeats: 2
    order: shuffled
  - sweep:
      cough_cell: [0, 2]
      orientation: [N, W]
      purifier: [{cell: [2, 2], fan: 3}, {cell: [0, 1], fan: 3}, {cell: policy, fan: 3}]
    repeats: 2
    order: shuffled
