# the quickstart, with two mistakes
name: my-protocol
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
seed: 1
trials:
- trial: {cough_cell: [1, 1], orientation: N}
- trial: {cough_cell: [0, 1], orientation: E}
- trial: {cough_cell: [3, 1], orientation: S}
- trial:
      cough_cell: [1, 1]
      baselin: 30 s
