# The paper's adaptation study (Table III): the same trials under three changes of setup,
# each made by hand between prompts: furniture added, the AC moved, its fan speed changed.
name: adaptation
description: furniture added, AC moved, AC fan speed changed
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
seed: 17
defaults:
  baseline: 2 min
  record: 15 min
  settle: {until: baseline, within: 3 ug/m3, hold: 30 s, timeout: 20 min}
  ac: {power: on, fan: low, location: north}
  purifier: {cell: [0, 0], fan: 3}
trials:
  - sweep:                            # reference setup
      cough_cell: [[1, 1], [2, 1]]
      orientation: [N, E]
    order: shuffled
  - prompt: "Add the two chairs, the cardboard box and the file cabinet (layout 'furnished'); press Enter"
  - sweep:
      cough_cell: [[1, 1], [2, 1]]
      orientation: [N, E]
      layout: furnished
    order: shuffled
  - prompt: "Remove the added furniture and move the AC unit to the east wall; press Enter"
  - sweep:
      cough_cell: [[1, 1], [2, 1]]
      orientation: [N, E]
      ac: {power: on, fan: low, location: east}
    order: shuffled
  - prompt: "Move the AC unit back to the north wall and set its fan to high; press Enter"
  - sweep:
      cough_cell: [[1, 1], [2, 1]]
      orientation: [N, E]
      ac: {power: on, fan: high, location: north}
    order: shuffled
