# Every role on the simulated testbed, the microphone array included.
name: sim-audio
description: the simulated testbed with its microphone array (no hardware)
sensors:
  "*": {driver: sim}            # every sensor of the testbed
cougher:
  rover: {driver: sim, speed: 0.2 m/s}
  fog: {driver: sim}
  compressor: {driver: sim}
purifier:
  rover: {driver: sim, speed: 0.2 m/s}
  fan: {driver: sim, model: core-200s}
ac: {driver: sim}
# The simulated testbed with its 4-microphone array: like sim.yaml, plus the audio (room
# background and, with the audio extra, each cough rendered at the array; about 130 kB per
# simulated second into the MCAP and the FLACs).
microphone: {driver: sim}
