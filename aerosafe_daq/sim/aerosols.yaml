# The aerosols the simulated testbed can release (`aerosol:` in a testbed or protocol,
# `aerosafe sim trial --aerosol NAME`). A lab can describe its own in a file of this shape.
#   cmd_um, gsd        lognormal count median diameter (um) and geometric standard deviation
#   density_g_cm3      particle density
#   deposition_per_h   still-air deposition rate for particles the size of each SPS30 bin
#                      (0.3-0.5, 0.5-1, 1-2.5, 2.5-4, 4-10 um; REFERENCE section 7)
#   volatile_fraction  share of a fresh particle's mass that evaporates
#   evaporation_s      time constant of that evaporation for a 1 um particle (grows as d^2)
#   sps30_response     what an SPS30 reports of each bin's true number and mass
fog:
  description: >-
    Glycol/water droplets of a fog machine (the cough emulator's). Mostly below 1 um as an
    SPS30 reports it (fresh PM1/PM2.5 about 0.8); most of the mass is volatile and
    evaporates, smallest droplets first, leaving a residue that behaves like any particle.
  cmd_um: 0.35
  gsd: 1.6
  density_g_cm3: 1.05
  deposition_per_h: [0.3, 0.4, 1.0, 1.5, 4.0]
  volatile_fraction: 0.99
  evaporation_s: 40
  sps30_response: [1.0, 1.0, 1.0, 1.0, 1.0]
salt:
  description: >-
    Dry nebulised salt, non-volatile: the aerosol of a CADR test. Size fitted to the SPS30
    mass ratios of the robwiss chamber's Core 400S runs (PM1/PM2.5 0.43, PM4/PM2.5 1.44,
    PM10/PM2.5 1.53; this gives 0.42, 1.28, 1.59).
  cmd_um: 0.09
  gsd: 2.73
  density_g_cm3: 2.16
  deposition_per_h: [0.2, 0.4, 0.9, 1.5, 4.0]
  sps30_response: [1.0, 1.0, 1.0, 1.0, 1.0]
respiratory:
  description: >-
    Dried respiratory droplet nuclei (bronchiolar and laryngeal modes together), non-volatile:
    what carries an airborne infection. Mostly 1-4 um; the SPS30 under-reports its coarse
    bins, whose mass it estimates from smaller particles.
  cmd_um: 0.9
  gsd: 1.9
  density_g_cm3: 1.2
  deposition_per_h: [0.2, 0.4, 0.9, 1.5, 4.0]
  sps30_response: [1.0, 1.0, 1.0, 0.7, 0.4]
