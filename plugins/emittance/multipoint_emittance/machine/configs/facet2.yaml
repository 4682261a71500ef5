# FACET-II injector (IN10): SOL1, CQ1, SQ1 controls; Q5 = QUAD:IN10:525 scan quad; OTR screen PROF:IN10:571.
# PV names marked "INVENTED" are not in our references: check them on the real machine before use.
# Public sources disagree on the sign convention of QUAD:IN10:525 and on image PV names and row order.
name: facet2
description: FACET-II injector, Q5 scan onto OTR screen PROF:IN10:571
energy_mev: 125.0

controls:
  - name: SOL1
    setpoint_pv: SOLN:IN10:121:BCTRL
    readback_pv: SOLN:IN10:121:BACT
    units: kG m
    bounds: [0.37, 0.41]       # paper, FACET-II run
    atol: 0.01                 # FACET-II waits for 0.01 kG
    rtol: 0.0
  - name: CQ1
    setpoint_pv: QUAD:IN10:121:BCTRL
    readback_pv: QUAD:IN10:121:BACT
    units: kG
    bounds: [-0.01, 0.01]
    atol: 0.001                # INVENTED: 0.01 kG is as wide as the bounds; check with operators
    rtol: 0.0
  - name: SQ1
    setpoint_pv: QUAD:IN10:122:BCTRL
    readback_pv: QUAD:IN10:122:BACT
    units: kG
    bounds: [-0.01, 0.01]
    atol: 0.001
    rtol: 0.0

scan_quad:
  name: Q5
  setpoint_pv: QUAD:IN10:525:BCTRL
  readback_pv: QUAD:IN10:525:BACT
  units: kG
  bounds: [-8.0, 2.0]          # as the physics beamline facet-ii; sign convention to be checked on the machine
  atol: 0.01
  rtol: 0.0
  length_m: 0.108

beam_state:
  rate_pv: IOC:BSY0:MP01:PC_RATE     # from LCLS configurations: check that FACET-II uses it
  min_rate_hz: 1.0
  permit_pv: BCS:MCC0:1:BEAMPMSV     # from LCLS configurations: check that FACET-II uses it
  permit_ok_values: [1]
  wait_s: 10.0
  poll_s: 0.1

diagnostic: OTR
diagnostics:
  OTR:
    type: otr
    drift_m: 2.7012
    design_beta_m: 1.11
    design_alpha: -0.098
    # INVENTED areaDetector-style image PV names: check on the real machine.
    image_pv: PROF:IN10:571:Image:ArrayData
    width_pv: PROF:IN10:571:Image:ArraySize0_RBV
    height_pv: PROF:IN10:571:Image:ArraySize1_RBV
    counter_pv: PROF:IN10:571:Image:ArrayCounter_RBV
    resolution_pv: PROF:IN10:571:RESOLUTION
    background_pv: PROF:IN10:571:BACKGROUND   # INVENTED (served by the simulated IOC)
    order: C
    n_images: 4                # FACET-II averages 4 background-subtracted images
    retries: 2

timing:
  settle_s: 3.0                # FACET-II waits 3 s for the magnet
  magnet_timeout_s: 10.0
  poll_s: 0.1                  # FACET-II polls every 0.1 s
  connection_timeout_s: 5.0
  put_timeout_s: 5.0

safety:
  max_magnet_failures: 2
  max_consecutive_failures: 10

simulation:
  fault_prefix: "SIM:FACET2:"
  initial: {SOL1: 0.39, CQ1: 0.0, SQ1: 0.0, Q5: -3.0}
  drive_limits: {SOL1: [0.0, 1.0], CQ1: [-0.5, 0.5], SQ1: [-0.5, 0.5], Q5: [-20.0, 20.0]}
  ramp_delay_s: 0.2
  ramp_rate: 5.0
  frame_period_s: 0.1
  image_width: 160
  image_height: 128
  resolution_um: 40.0          # FACET-II beams reach mm sizes over the scan
  rate_hz: 30.0
