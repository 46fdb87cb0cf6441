# Every role on the simulated testbed but the microphone (sim-audio.yaml has it too): the
# physics digital twin behind the same interfaces.
name: sim
description: the simulated testbed (no hardware)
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
# The simulated 4-microphone array renders room background and, with the audio extra, each
# cough (about 130 kB of audio per simulated second, into the MCAP and audio/trial-NNNN.flac).
# Uncomment to record it.
# microphone: {driver: sim}
