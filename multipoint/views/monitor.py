"""The live monitor: a sink of the run loop that streams a run to rerun (a file, a viewer, or both).

Every step is logged on the ``step`` timeline (the measurement index) and the ``wall_time`` timeline (when
it was measured). Entity paths (``<obs>``: an observable, ``<var>``: a joint variable, ``<c>``: a control):

- ``measurements/values/<obs>``, ``measurements/point/<var>``: every measurement (NaN where it failed);
  ``measurements/log``: one text line per measurement, failures at WARN level with the reason, and why the
  run stopped if it ended early (an error or Ctrl-C) at ERROR level;
- ``controls/<c>/measured``: the control trajectory; ``controls/<c>/estimate``: the estimated optimum (the
  recommended controls); ``controls/<c>/argmin``: each estimate's own minimiser, which the recommendation
  averages with recency weights (its scatter is the noise the average removes);
- ``estimate/objective/{mean,plus_std,minus_std,at_posterior_mean,samples,true}``: its virtual objective with
  the spread over posterior samples (``true`` only for benchmarks with a ground truth);
  ``estimate/valid_samples``: on how many samples the procedure succeeded there (few: a vague model);
- ``posterior_scan/<obs>``: the paper's figures 9 and 10: posterior samples (grey), posterior mean (red) and the
  measurements near the estimated controls (blue) along the measurement variable, at the estimate. The curves
  under ``posterior_scan/<obs>/data`` are in physical units; a transform maps them onto a framed canvas with
  tick labels (``posterior_scan/<obs>/axes``);
- ``eig/slice``: the EIG over a 2-D slice of the joint domain through the chosen point (image, rows top to
  bottom = second axis high to low), with the chosen point and the execution paths; ``eig/value``;
- ``feasibility/slice``: the feasibility model's P(success) on the EIG slice's grid (colour range 0-1), with the
  chosen point, once the model is active (a failure seen or a known constraint declared; the acquisition is
  EIG x P(success)); ``feasibility/p_success``: P(success) of each chosen point (1 while inactive);
- ``convergence/prediction_error/<obs>`` (measured minus predicted, physical units) and
  ``convergence/z_score/<obs>`` (that over the predictive std): the paper's convergence monitor;
- ``timing/<part>``: seconds per step for each part of the suggestion (fit, sampling, virtual_objective,
  acquisition, total), the measurement, this monitor, and the whole step.

rerun is imported here only, when a monitor is built, so a run without it never loads rerun. Serving binds
``127.0.0.1`` unless another address is given (the command line asks for ``--allow-remote`` then).
"""

from __future__ import annotations

import math
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from multipoint.optimiser.diagnostics import Diagnostics, EIGSlice, PosteriorScan
from multipoint.views.addresses import host_port, local_address

if TYPE_CHECKING:  # pragma: no cover
    from multipoint.optimiser.bax import MultipointBAX
    from multipoint.optimiser.steps import RunResult, RunStop, StepReport

# canvas of the posterior-scan plots (2-D view units; y grows downwards in a 2-D view)
_W, _H = 100.0, 60.0
_GREY, _RED, _BLUE = (150, 150, 150, 110), (220, 40, 40, 255), (40, 90, 230, 255)


def _f(v) -> float:
    return float("nan") if v is None else float(v)


def _nice(v: float) -> str:
    return f"{v:.3g}"


class RerunMonitor:
    """Sink of the run loop that logs every step to a rerun recording.

    Args:
        bax: the optimiser of the run (for the posterior scans and EIG slices; never refitted here).
        path: write the recording to this ``.rrd`` file.
        serve_port: also serve it over gRPC on this port (a viewer connects to
            ``rerun+http://BIND:PORT/proxy``; data logged before it connects is replayed).
        bind: the address to serve on (default loopback).
        diagnostics: share the per-step diagnostics with other sinks (one is made if not given).
        application_id, recording_id: rerun identifiers (a fresh id by default, so runs never merge).
    """

    def __init__(
        self,
        bax: "MultipointBAX",
        path: str | Path | None = None,
        serve_port: int | None = None,
        bind: str = "127.0.0.1",
        diagnostics: Diagnostics | None = None,
        application_id: str = "multipoint",
        recording_id: str | None = None,
    ):
        if path is None and serve_port is None:
            raise ValueError("RerunMonitor: give a recording path, a serve_port, or both")
        import rerun as rr  # lazily: the core and a run without a monitor never import rerun

        self.rr = rr
        self.bax = bax
        self.path = None if path is None else Path(path)
        self.serve_port, self.bind = serve_port, bind
        self.diagnostics = diagnostics or Diagnostics(bax, eig=True)
        self.diagnostics.eig = True
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id or str(uuid.uuid4()))
        self._t = time.perf_counter()
        self._closed = False

    @property
    def url(self) -> str | None:
        """Where a viewer on this host connects when serving (``[::1]`` for IPv6; loopback for a wildcard bind)."""
        if self.serve_port is None:
            return None
        return f"rerun+http://{host_port(local_address(self.bind), self.serve_port)}/proxy"

    # -- layout --------------------------------------------------------------------------------------
    def blueprint(self):
        """The default layout: objective, convergence and timing | posterior scans and EIG | controls and log."""
        import rerun.blueprint as rrb

        dom, obs = self.bax.domain, self.bax.observable_names
        left = rrb.Vertical(
            rrb.TimeSeriesView(origin="estimate/objective", name="estimated optimum: virtual objective"),
            rrb.TimeSeriesView(origin="convergence/prediction_error", name="prediction error (measured - predicted)"),
            rrb.TimeSeriesView(origin="convergence/z_score", name="prediction error / predictive std"),
            rrb.TimeSeriesView(origin="estimate/valid_samples", name="posterior samples the estimate rests on"),
            rrb.TimeSeriesView(origin="timing", name="seconds per step"),
        )
        bounds = rrb.VisualBounds2D(x_range=[-22.0, _W + 4.0], y_range=[-8.0, _H + 10.0])
        middle = rrb.Vertical(
            *[
                rrb.Spatial2DView(
                    origin=f"posterior_scan/{o}", name=f"posterior scan at the estimate: {o}", visual_bounds=bounds
                )
                for o in obs
            ],
            rrb.Horizontal(
                rrb.Spatial2DView(origin="eig/slice", name="EIG slice through the chosen point"),
                rrb.Spatial2DView(origin="feasibility/slice", name="P(success) on the same slice"),
            ),
        )
        right = rrb.Vertical(
            *[
                rrb.TimeSeriesView(origin=f"controls/{c}", name=f"{c}: measured and estimated")
                for c in dom.control_names
            ],
            rrb.TimeSeriesView(origin="measurements/values", name="measurements"),
            rrb.TextLogView(origin="measurements/log", name="measurement log"),
        )
        return rrb.Blueprint(rrb.Horizontal(left, middle, right, column_shares=[1, 1, 1]), collapse_panels=True)

    # -- sink ----------------------------------------------------------------------------------------
    def on_start(self, info: dict) -> None:
        rr, rec = self.rr, self.rec
        sinks = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.path)))
        if self.serve_port is not None:
            # rerun parses "bind_ip:port": an IPv6 address needs its brackets (rerun-sdk 0.41 refuses "::1" bare)
            bind = f"[{self.bind}]" if ":" in self.bind else self.bind
            sinks.append(rr.GrpcServerSink(bind_ip=bind, port=self.serve_port))
        rec.set_sinks(*sinks, default_blueprint=self.blueprint())
        prob = info["problem"]
        rec.send_recording_name(f"{prob['name']}: {info['n_measurements']} measurements")
        lines = [
            f"# {prob['name']}",
            "",
            f"{info['n_measurements']} measurements"
            + (f", resumed after {info['resumed_from']}" if info.get("resumed_from") else ""),
            "",
            "| variable | role | lower | upper | unit |",
            "|---|---|---|---|---|",
        ]
        lines += [f"| {v['name']} | {v['role']} | {v['lower']} | {v['upper']} | {v['unit']} |" for v in prob["domain"]]
        lines += ["", "observables: " + ", ".join(prob["observables"])]
        rec.log("run/info", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)
        for o in self.bax.observable_names:
            rec.log(f"measurements/values/{o}", rr.SeriesPoints(names=o, marker_sizes=3.0), static=True)
        for c in self.bax.domain.control_names:
            rec.log(f"controls/{c}/measured", rr.SeriesPoints(names="measured", marker_sizes=2.5), static=True)
            rec.log(f"controls/{c}/estimate", rr.SeriesLines(names="estimate", widths=2.0), static=True)
            rec.log(
                f"controls/{c}/argmin",
                rr.SeriesPoints(names="estimate's own minimiser", colors=_GREY, marker_sizes=1.5),
                static=True,
            )
        rec.log("estimate/objective/samples", rr.SeriesPoints(colors=_GREY, marker_sizes=1.5), static=True)
        rec.log("estimate/objective/mean", rr.SeriesLines(names="mean over samples", widths=2.0), static=True)
        for k in ("plus_std", "minus_std"):
            rec.log(f"estimate/objective/{k}", rr.SeriesLines(names=k.replace("_", " "), colors=_GREY), static=True)
        self._t = time.perf_counter()

    def _log_estimate_controls(self, est) -> None:
        for c, v, a in zip(self.bax.domain.control_names, est.controls.tolist(), est.argmin.tolist()):
            self.rec.log(f"controls/{c}/estimate", self.rr.Scalars(v))
            self.rec.log(f"controls/{c}/argmin", self.rr.Scalars(a))

    def _log_interval(self, est) -> None:
        """The estimate's reported interval (the model pooled with its rougher copies), where it is defined."""
        if est.interval is not None and all(math.isfinite(v) for v in est.interval):
            self.rec.log("estimate/objective/interval_low", self.rr.Scalars(est.interval[0]))
            self.rec.log("estimate/objective/interval_high", self.rr.Scalars(est.interval[1]))

    def on_step(self, report: "StepReport") -> None:
        rr, rec, bax = self.rr, self.rec, self.bax
        dom, obs = bax.domain, bax.observable_names
        now = time.perf_counter()
        step_seconds, self._t = now - self._t, now
        diag = self.diagnostics.for_step(report)
        t0 = time.perf_counter()
        rec.set_time("step", sequence=report.step)
        rec.set_time("wall_time", timestamp=report.wall_time)
        values, point = report.values.tolist(), report.point.tolist()
        for o, v in zip(obs, values):
            rec.log(f"measurements/values/{o}", rr.Scalars(v))
        for n, v in zip(dom.names, point):
            rec.log(f"measurements/point/{n}", rr.Scalars(v))
        text = (
            f"step {report.step} ({report.info.kind}): "
            + ", ".join(f"{o}={v:.6g}" for o, v in zip(obs, values))
            + " at "
            + ", ".join(f"{n}={v:.6g}" for n, v in zip(dom.names, point))
        )
        if report.reason:
            rec.log("measurements/log", rr.TextLog(f"{text}: FAILED: {report.reason}", level=rr.TextLogLevel.WARN))
        else:
            rec.log("measurements/log", rr.TextLog(text, level=rr.TextLogLevel.INFO))
        for c, v in zip(dom.control_names, report.point[list(dom.control_index)].tolist()):
            rec.log(f"controls/{c}/measured", rr.Scalars(v))
        est = report.estimate
        if est is not None:
            self._log_estimate_controls(est)
            rec.log("estimate/objective/mean", rr.Scalars(est.objective_mean))
            if math.isfinite(est.objective_std):
                rec.log("estimate/objective/plus_std", rr.Scalars(est.objective_mean + est.objective_std))
                rec.log("estimate/objective/minus_std", rr.Scalars(est.objective_mean - est.objective_std))
            rec.log("estimate/objective/at_posterior_mean", rr.Scalars(est.objective_at_mean))
            self._log_interval(est)
            # how many posterior samples the estimate rests on: a falling count says the model is vague
            rec.log("estimate/valid_samples", rr.Scalars(est.n_valid))
            finite = est.samples[torch.isfinite(est.samples)]
            if finite.numel():
                rec.log("estimate/objective/samples", rr.Scalars(finite.tolist()))
        if diag.true_objective is not None:
            rec.log("estimate/objective/true", rr.Scalars(diag.true_objective))
        if diag.scan is not None:
            self._log_scan(diag.scan)
        if diag.eig is not None:
            self._log_eig(diag.eig)
            rec.log("eig/value", rr.Scalars(report.info.acquisition_value))
            if diag.eig.p_success is not None:
                self._log_p_success(diag.eig)
        rec.log("feasibility/p_success", rr.Scalars(report.info.p_success))
        if diag.prediction_error is not None and diag.z_score is not None:  # set together
            for k, o in enumerate(obs):
                rec.log(f"convergence/prediction_error/{o}", rr.Scalars(float(diag.prediction_error[k])))
                rec.log(f"convergence/z_score/{o}", rr.Scalars(float(diag.z_score[k])))
        for part, secs in report.info.timings.items():
            rec.log(f"timing/{part}", rr.Scalars(secs))
        rec.log("timing/measure", rr.Scalars(report.measure_time))
        rec.log("timing/step", rr.Scalars(step_seconds))
        rec.log("timing/monitor", rr.Scalars(diag.seconds + time.perf_counter() - t0))

    def on_end(self, result: "RunResult") -> None:
        if self._closed:
            return
        rr, rec = self.rr, self.rec
        final, est = self.diagnostics.for_end(result), result.estimate
        if final is not None and est is not None:  # for_end makes one only with an estimate
            rec.set_time("step", sequence=final.step)
            rec.set_time("wall_time", timestamp=time.time())
            self._log_estimate_controls(est)
            rec.log("estimate/objective/mean", rr.Scalars(est.objective_mean))
            self._log_interval(est)
            if final.true_objective is not None:
                rec.log("estimate/objective/true", rr.Scalars(final.true_objective))
            if final.scan is not None:
                self._log_scan(final.scan)
        self.close()

    def on_stop(self, stop: "RunStop") -> None:
        if self._closed:
            return
        self.rec.set_time("step", sequence=stop.n_measured)  # the measurement that was not made
        self.rec.set_time("wall_time", timestamp=time.time())
        self.rec.log(
            "measurements/log",
            self.rr.TextLog(
                f"run stopped after {stop.n_measured} of {stop.n_measurements} measurements: {stop.reason}",
                level=self.rr.TextLogLevel.ERROR,
            ),
        )
        self.close()

    def close(self) -> None:
        """Flush and disconnect (also stops serving). Safe to call twice."""
        if not self._closed:
            self.rec.flush(timeout_sec=10.0)
            self.rec.disconnect()
            self._closed = True

    # -- drawing -------------------------------------------------------------------------------------
    def _log_scan(self, scan: PosteriorScan) -> None:
        """Curves in physical units under ``data``; a transform places them on the canvas; ticks on ``axes``."""
        rr, rec = self.rr, self.rec
        unit = {v.name: v.unit for v in self.bax.domain.variables}.get(scan.variable, "")
        z = scan.settings
        for k, o in enumerate(self.bax.observable_names):
            curves, mean = scan.samples[..., k], scan.mean[:, k]
            meas = scan.measured_values[:, k]
            ok = torch.isfinite(meas)
            shown = torch.cat([curves.reshape(-1), mean, meas[ok]])
            shown = shown[torch.isfinite(shown)]
            if not shown.numel():
                continue
            lo, hi = float(shown.min()), float(shown.max())
            pad = 0.05 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.05
            lo, hi = lo - pad, hi + pad
            z0, z1 = float(z[0]), float(z[-1])
            sx, sy = _W / (z1 - z0), _H / (hi - lo)
            # value lo maps to the bottom of the canvas (y = _H): y = _H - (v - lo) sy
            rec.log(
                f"posterior_scan/{o}/data",
                rr.Transform3D(translation=[-z0 * sx, _H + lo * sy, 0.0], scale=[sx, -sy, 1.0]),
            )
            strips = torch.stack([z.expand_as(curves), curves], -1)
            rec.log(
                f"posterior_scan/{o}/data/samples",
                rr.LineStrips2D(strips.numpy(), colors=_GREY, radii=rr.Radius.ui_points(1.0)),
            )
            rec.log(
                f"posterior_scan/{o}/data/mean",
                rr.LineStrips2D(
                    torch.stack([z, mean], -1).unsqueeze(0).numpy(),
                    colors=_RED,
                    radii=rr.Radius.ui_points(2.0),
                    labels="posterior mean",
                ),
            )
            pts = torch.stack([scan.measured_settings[ok], meas[ok]], -1)
            rec.log(
                f"posterior_scan/{o}/data/measured",
                rr.Points2D(pts.reshape(-1, 2).numpy(), colors=_BLUE, radii=rr.Radius.ui_points(4.0)),
            )
            ticks, labels = [], []
            for i in range(5):
                f = i / 4
                ticks.append([f * _W, _H + 4.0])
                labels.append(_nice(z0 + f * (z1 - z0)))
                ticks.append([-10.0, _H - f * _H])
                labels.append(_nice(lo + f * (hi - lo)))
            ticks.append([_W / 2, _H + 9.0])
            labels.append(f"{scan.variable} [{unit}]" if unit else scan.variable)
            ticks.append([-10.0, -5.0])
            labels.append(o)
            rec.log(f"posterior_scan/{o}/axes", rr.Boxes2D(mins=[0.0, 0.0], sizes=[_W, _H], colors=(90, 90, 90, 255)))
            rec.log(f"posterior_scan/{o}/axes/ticks", rr.Points2D(ticks, labels=labels, radii=0.01, show_labels=True))

    def _log_p_success(self, sl: EIGSlice) -> None:
        """The feasibility model's P(success) on the EIG slice's grid (fixed range 0-1), with the chosen point."""
        rr, rec = self.rr, self.rec
        if sl.p_success is None:  # a slice without a feasibility model: nothing to show
            return
        img = sl.p_success.flip(0).to(torch.float32).numpy()  # same orientation as the EIG slice
        rec.log("feasibility/slice", rr.DepthImage(img, colormap="viridis", depth_range=[0.0, 1.0]))
        nb, na = img.shape
        a0, a1, b0, b1 = float(sl.a[0]), float(sl.a[-1]), float(sl.b[0]), float(sl.b[-1])
        px = (float(sl.point[0]) - a0) / (a1 - a0) * (na - 1) + 0.5
        py = (nb - 1) - (float(sl.point[1]) - b0) / (b1 - b0) * (nb - 1) + 0.5
        rec.log("feasibility/slice/chosen", rr.Points2D([[px, py]], colors=_RED, radii=rr.Radius.ui_points(6.0)))

    def _log_eig(self, sl: EIGSlice) -> None:
        rr, rec = self.rr, self.rec
        img = sl.values.flip(0).to(torch.float32).numpy()  # row 0 on top: the second axis decreases downwards
        nb, na = img.shape
        lo, hi = float(img.min()), float(img.max())
        rec.log("eig/slice", rr.DepthImage(img, colormap="viridis", depth_range=[lo, hi if hi > lo else lo + 1]))

        def pixels(xy: torch.Tensor) -> torch.Tensor:
            a0, a1, b0, b1 = float(sl.a[0]), float(sl.a[-1]), float(sl.b[0]), float(sl.b[-1])
            px = (xy[:, 0] - a0) / (a1 - a0) * (na - 1) + 0.5
            py = (nb - 1) - (xy[:, 1] - b0) / (b1 - b0) * (nb - 1) + 0.5
            return torch.stack([px, py], -1)

        rec.log(
            "eig/slice/path",
            rr.Points2D(pixels(sl.path).numpy(), colors=(255, 255, 255, 120), radii=rr.Radius.ui_points(2.0)),
        )
        rec.log(
            "eig/slice/chosen",
            rr.Points2D(
                pixels(sl.point.reshape(1, 2)).numpy(),
                colors=_RED,
                radii=rr.Radius.ui_points(6.0),
                labels=f"chosen ({sl.axes[0]}, {sl.axes[1]})",
            ),
        )
