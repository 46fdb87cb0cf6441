# The models' training corpus. First the paper's data collection with the purifier off: every
# cell and orientation with the AC off and at each fan speed. Then the purifier, over every
# condition a lab varies (purifier cell and fan, AC state and wall, furniture, cough cell and
# heading): their full factorial is 8,000-odd trials, so a seeded draw of 240 of them. Last,
# eight conditions run three times each, so the corpus shows how much a repeat differs.
# Run it with run-to-run spread (make corpus does: variability 'testbed' on the sim profile).
name: grid-sweep
description: every cell x orientation x AC setting; then the purifier across every condition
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
      ac: [{power: off}, {power: on, fan: low, location: north},
           {power: on, fan: high, location: north}, {power: on, fan: low, location: east},
           {power: on, fan: high, location: east}]
      layout: [base, furnished]
      cough_cell: all
      orientation: all
      purifier: [{cell: all, fan: 1}, {cell: all, fan: 2}, {cell: all, fan: 3}]
    sample: 240                   # of the runnable combinations, drawn with the seed
    order: {blocked: ac}
  - sweep:
      ac: [{power: off}, {power: on, fan: low}]
      cough_cell: [[1, 1], [0, 2]]
      orientation: [N, E]
      purifier: {cell: [2, 0], fan: 3}
    repeats: 3
    order: shuffled
