# LCLS injector, Q525 scan onto wire WS02 (the paper's live run)
# Constants from shared/reference/emittance.md. scan_quad.bounds_kg is an assumed setting range wider than
# the rough scan (replace it with the magnet's BCTRL DRVL/DRVH limits); polarity is the sign that makes a
# positive setting focus in x.
name: lcls-ws02
description: "LCLS injector, Q525 scan onto wire WS02 (the paper's live run)"
energy_mev: 135
charge_pc: 250
scan_quad:
  name: Q525
  pv: "QUAD:IN20:525"
  length_m: 0.108
  bounds_kg: [-8.0, 2.0]
  rough_kg: [-6.0, -4.0, -2.0, 0.0]
  polarity: 1
screen:
  name: WS02
  pv: "WIRE:IN20:561"
  kind: wire
downstream:
  drift_m: 2.11
design_twiss:
  x: {beta: 1.113, alpha: 0.068}
  y: {beta: 1.113, alpha: 0.068}
controls:
  - {name: SOL1, pv: "SOLN:IN20:121:BCTRL", lower: 0.46, upper: 0.485, unit: "kG m"}
  - {name: CQ1, pv: "QUAD:IN20:121:BCTRL", lower: -0.015, upper: 0.015, unit: kG}
  - {name: SQ1, pv: "QUAD:IN20:122:BCTRL", lower: -0.015, upper: 0.015, unit: kG}
