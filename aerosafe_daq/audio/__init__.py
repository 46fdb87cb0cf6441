"""The sensing front: cough detection (and, beside it, localization) from the microphone array.

- :mod:`.frontend` — the exact VGGish log-mel front end (numpy/scipy): 96 x 64 patches, 0.96 s.
- :mod:`.synth` — synthetic labelled clips (cough bursts, espeak-ng speech, hospital noise).
- :mod:`.datasets` — readers for the ESC-50, COUGHVID, FluSense and Coswara layouts, and the two
  real non-cough recordings from PyPI wheels.
- :mod:`.classifier` — the small VGGish-architecture CNN (torch, the ``[ml]`` extra): training
  with the paper's augmentations, Table I, false alarms per hour, detection.

Nothing is imported here, so ``import aerosafe_daq.audio`` stays cheap and torch-free.
"""
