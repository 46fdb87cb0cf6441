# Every role on the simulated testbed: the physics digital twin behind the same interfaces.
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
microphone: {driver: sim}
