# Respiratory droplet nuclei instead of fog, for the risk questions (exposure, placement by
# exposure): what carries an airborne infection is smaller and does not evaporate, so it stays
# airborne longer than theatrical fog. A seeded draw over the conditions of the grid sweep.
name: risk-sweep
description: respiratory aerosol across AC, purifier cell and fan, cough cell and heading
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
aerosol: respiratory
seed: 11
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
    sample: 24
    order: {blocked: ac}
  - sweep:
      ac: [{power: off}, {power: on, fan: low}, {power: on, fan: high}]
      cough_cell: all
      orientation: all
      purifier: [{cell: all, fan: 1}, {cell: all, fan: 3}]
    sample: 48
    order: {blocked: ac}
