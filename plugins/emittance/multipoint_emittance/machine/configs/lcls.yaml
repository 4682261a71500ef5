# LCLS copper injector (IN20): SOL1, CQ1, SQ1 controls; Q5 = QUAD:IN20:525 (QE04) scan quad.
# PV names marked "INVENTED" are not in our references: check them on the real machine before use.
name: lcls
description: LCLS injector, Q5 scan onto wire WS02 (the paper's live run) or screen OTR2
energy_mev: 135.0

controls:
  - name: SOL1
    setpoint_pv: SOLN:IN20:121:BCTRL
    readback_pv: SOLN:IN20:121:BACT
    units: kG m
    bounds: [0.46, 0.485]      # paper, simulation and live runs
    atol: 1.0e-4
    rtol: 1.0e-3               # LCLS re-reads with rtol 1e-3
  - name: CQ1
    setpoint_pv: QUAD:IN20:121:BCTRL
    readback_pv: QUAD:IN20:121:BACT
    units: kG
    bounds: [-0.015, 0.015]    # paper, live run
    atol: 1.0e-4
    rtol: 1.0e-3
  - name: SQ1
    setpoint_pv: QUAD:IN20:122:BCTRL
    readback_pv: QUAD:IN20:122:BACT
    units: kG
    bounds: [-0.015, 0.015]
    atol: 1.0e-4
    rtol: 1.0e-3

scan_quad:
  name: Q5
  setpoint_pv: QUAD:IN20:525:BCTRL
  readback_pv: QUAD:IN20:525:BACT
  units: kG
  bounds: [-8.0, 2.0]          # as the physics beamline lcls-ws02; LCLS scans Q525 over negative values
  atol: 1.0e-3
  rtol: 1.0e-3
  length_m: 0.108

beam_state:
  rate_pv: IOC:BSY0:MP01:PC_RATE
  min_rate_hz: 1.0
  permit_pv: BCS:MCC0:1:BEAMPMSV
  permit_ok_values: [1]        # INVENTED meaning: 1 = beam permitted; check on the real machine
  wait_s: 10.0
  poll_s: 0.2

diagnostic: WS02
diagnostics:
  WS02:
    type: wire
    drift_m: 2.11
    design_beta_m: 1.113
    design_alpha: 0.068
    # INVENTED wire-scanner PV names: check on the real machine.
    trigger_pv: WIRE:IN20:561:MEAS_TRIG
    abort_pv: WIRE:IN20:561:MEAS_ABORT
    status_pv: WIRE:IN20:561:MEAS_STATUS
    count_pv: WIRE:IN20:561:MEAS_COUNT
    done_value: 2
    failed_value: 3
    x_rms_pv: WIRE:IN20:561:XRMS
    y_rms_pv: WIRE:IN20:561:YRMS
    x_rms_err_pv: WIRE:IN20:561:XRMS_ERR
    y_rms_err_pv: WIRE:IN20:561:YRMS_ERR
    size_unit: um
    scan_timeout_s: 60.0       # scans take at least 18 s
    poll_s: 0.5
    retries: 1
  OTR2:
    type: otr
    drift_m: 2.26
    design_beta_m: 1.113
    design_alpha: -0.07
    # INVENTED areaDetector-style image PV names: check on the real machine (sources disagree).
    image_pv: OTRS:IN20:571:Image:ArrayData
    width_pv: OTRS:IN20:571:Image:ArraySize0_RBV
    height_pv: OTRS:IN20:571:Image:ArraySize1_RBV
    counter_pv: OTRS:IN20:571:Image:ArrayCounter_RBV
    resolution_pv: OTRS:IN20:571:RESOLUTION
    background_pv: OTRS:IN20:571:BACKGROUND   # INVENTED (served by the simulated IOC)
    order: C
    n_images: 4

timing:
  settle_s: 3.0                # LCLS settle delay
  magnet_timeout_s: 10.0
  poll_s: 0.1
  connection_timeout_s: 5.0
  put_timeout_s: 5.0

safety:
  max_magnet_failures: 2
  max_consecutive_failures: 10

# Only for the simulated IOC (`multipoint emittance ioc --machine lcls`).
simulation:
  fault_prefix: "SIM:LCLS:"    # simulation-only PVs
  initial: {SOL1: 0.4725, CQ1: 0.0, SQ1: 0.0, Q5: -3.0}
  drive_limits: {SOL1: [0.0, 1.0], CQ1: [-0.5, 0.5], SQ1: [-0.5, 0.5], Q5: [-20.0, 20.0]}
  ramp_delay_s: 0.2
  ramp_rate: 5.0
  wire_scan_s: 18.0
  wire_noise: 0.03
  frame_period_s: 0.1
  rate_hz: 120.0
