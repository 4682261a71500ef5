# The LCLS Cu injector surrogate as the source of an emittance problem.
# Model variables by their PV names, as in the model's config: GitHub slaclab/lcls_cu_injector_ml_model,
# lcls_cu_inj_model/resources/model_config.yaml (inputs SOLN:IN20:121:BCTRL, QUAD:IN20:121:BCTRL,
# QUAD:IN20:122:BCTRL, QUAD:IN20:525:BCTRL; outputs OTRS:IN20:571:XRMS / YRMS in um, the rms sizes at OTR2,
# and norm_emit_x / norm_emit_y in m.rad, the network's own normalised emittances).
# The controls are the beamline's (lcls-otr2: SOL1, CQ1, SQ1), matched by their `pv`.
beamline: lcls-otr2
scan_quad: QUAD:IN20:525:BCTRL
sizes:
  x: OTRS:IN20:571:XRMS
  y: OTRS:IN20:571:YRMS
emittance:
  x: norm_emit_x
  y: norm_emit_y
