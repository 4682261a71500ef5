"""Problem options are typed: ``-o``, a config file's ``problem:`` section and ``resume`` all go through the
problem's options model before anything is built, connected or measured; errors name the option, the value
and what was expected; ``multipoint problems NAME`` lists the options."""

from __future__ import annotations

import json
import sys
import textwrap

import pytest
import yaml

from multipoint.cli.exits import ExitCode
from multipoint.cli.main import main
from multipoint.record.store import read_jsonl

FAST_BAX = {
    "n_initial": 3,
    "n_samples": 4,
    "n_features": 128,
    "seed": 1,
    "model": {"fit_maxiter": 30},
    "acquisition": {"n_candidates": 64, "n_starts": 2, "steps": 2},
}


def _config(tmp_path, problem: dict | None = None):
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump({"bax": FAST_BAX, **({"problem": problem} if problem is not None else {})}))
    return str(path)


def test_a_nested_option_from_the_command_line_is_a_config_not_a_dict(tmp_path, one_thread, capsys):
    """Regression: ``-o minimiser='{"n_candidates": 64}'`` was accepted as a dict, and the run died with
    ``AttributeError: 'dict' object has no attribute 'n_candidates'`` at its first model-based step."""
    out = tmp_path / "run"
    code = main(
        [
            "run",
            "emittance-lcls-sim",
            "-n",
            "5",
            "--out",
            str(out),
            "--config",
            _config(tmp_path),
            "-o",
            'minimiser={"n_candidates": 64, "n_starts": 1, "steps": 2}',
            "--quiet",
        ]
    )
    # finished (3: with a warning, when the tiny test model's estimate has no spread over its samples)
    assert code in (ExitCode.OK, ExitCode.WARNINGS), capsys.readouterr().err
    kinds = [r["kind"] for r in read_jsonl(out / "steps.jsonl")]
    assert kinds[:3] == ["initial"] * 3 and set(kinds[3:]) <= {"eig", "entropy"} and len(kinds) == 5
    options = json.loads((out / "run.json").read_text())["problem_options"]
    # the record keeps every option, the defaults filled in
    assert options["minimiser"] == {
        "n_candidates": 64,
        "n_starts": 1,
        "steps": 2,
        "lr": 0.03,
        "method": "auto",
        "iterations": 4,
        "radius": 0.05,
        "max_step": 0.05,  # the emittance objective's own default (EmittanceMinimiserConfig)
    }
    assert options["virtual"]["mode"] == "adaptive" and options["seed"] == 0 and options["relative_noise"] == 0.1


def test_dotted_options_set_nested_ones_over_the_config_files(tmp_path, capsys):
    from multipoint.cli.main import _merge, _parse_options

    given = _parse_options(['minimiser={"n_candidates": 64}', "minimiser.steps=2", "virtual.mode=dense", "seed=3"])
    assert given == {"minimiser": {"n_candidates": 64, "steps": 2}, "virtual": {"mode": "dense"}, "seed": 3}
    section = {"minimiser": {"n_starts": 1, "steps": 9}, "thin": True}
    assert _merge(section, given) == {
        "minimiser": {"n_starts": 1, "steps": 2, "n_candidates": 64},
        "thin": True,
        "virtual": {"mode": "dense"},
        "seed": 3,
    }
    assert main(["run", "toy-parabola", "-o", "a..b=1"]) == 2
    assert "--option 'a..b=1': expected KEY=VALUE with KEY a name or dotted names" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, expected",
    [
        (
            ["emittance-lcls-sim", "-o", 'minimiser={"n_candidates": -5, "steps": "x"}'],
            ["'minimiser.n_candidates' = -5", "greater than or equal to 1", "'minimiser.steps' = 'x'", "valid integer"],
        ),
        (
            ["emittance-lcls-sim", "-o", "minimiser.n_candidates=0"],
            ["'minimiser.n_candidates' = 0", "greater than or equal to 1"],
        ),
        (
            ["emittance-lcls-sim", "-o", 'virtual={"mode": "fast"}'],
            ["'virtual.mode' = 'fast'", "'adaptive' or 'dense'"],
        ),
        (["emittance-lcls-sim", "-o", "adaptive=3"], ["'adaptive' = 3", "AdaptiveScanConfig"]),
        (
            ["emittance-lcls-sim", "-o", "virtual.nosuch=1"],
            ["'virtual.nosuch' = 1", "not an option", "interpolation_grid"],
        ),
        (["toy-parabola", "-o", "nosie_std=0.1"], ["'nosie_std' = 0.1", "not an option", "noise_std"]),
        (["toy-parabola", "-o", "n_controls=11"], ["'n_controls' = 11", "less than or equal to 10"]),
    ],
)
def test_bad_options_are_named_and_nothing_runs(tmp_path, capsys, argv, expected):
    out = tmp_path / "run"
    assert main(["run", argv[0], "--out", str(out), *argv[1:]]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: problem '{argv[0]}': option ")
    for text in expected:
        assert text in err, err
    assert not out.exists()


def test_the_config_files_problem_section_is_validated_the_same_way(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "toy-parabola", "--out", str(out), "--config", _config(tmp_path, {"noise_std": -1})]) == 2
    err = capsys.readouterr().err
    assert "option 'noise_std' = -1: Input should be greater than or equal to 0" in err and not out.exists()
    bad = tmp_path / "bad.yaml"
    bad.write_text("problem: [1, 2]\n")
    assert main(["run", "toy-parabola", "--out", str(out), "--config", str(bad)]) == 2
    assert "'problem' is [1, 2], expected a mapping of options" in capsys.readouterr().err


def test_a_bad_machine_option_is_refused_before_the_machine_is_connected_to(tmp_path, capsys, monkeypatch):
    from multipoint_emittance.machine import adapter

    def never(self, *a, **k):  # pragma: no cover - the failure this test guards against
        raise AssertionError("the machine adapter was opened with bad options")

    monkeypatch.setattr(adapter.MachineAdapter, "open", never)
    for option, text in [
        ('minimiser={"n_candidates": -5}', "'minimiser.n_candidates' = -5"),
        ("dry_run=0", "'dry_run' = 0: Input should be a valid boolean"),
        ("dry_run=no", "'dry_run' = 'no': Input should be a valid boolean"),
    ]:
        assert main(["run", "emittance-lcls-machine", "--out", str(tmp_path / "run"), "-o", option]) == 2
        assert text in capsys.readouterr().err


def test_resume_validates_the_recorded_options(tmp_path, capsys, one_thread):
    out = tmp_path / "run"
    assert (
        main(
            [
                "run",
                "toy-parabola",
                "-n",
                "2",
                "--out",
                str(out),
                "--config",
                _config(tmp_path),
                "-o",
                "seed=4",
                "--quiet",
            ]
        )
        == ExitCode.WARNINGS
    )  # within the initial design: no estimate
    meta = json.loads((out / "run.json").read_text())
    assert meta["problem_options"] == {"n_controls": 2, "noise_std": 0.02, "seed": 4, "scan_points": 13}
    meta["problem_options"]["scan_points"] = 2
    (out / "run.json").write_text(json.dumps(meta))
    assert main(["resume", str(out), "-n", "3", "--quiet"]) == 2
    assert (
        "problem 'toy-parabola': option 'scan_points' = 2: Input should be greater than or equal to 3"
        in capsys.readouterr().err
    )
    assert len(read_jsonl(out / "measurements.jsonl")) == 2  # nothing was measured


def test_problems_name_lists_options_with_types_defaults_and_descriptions(capsys):
    from multipoint_toys.parabola import ParabolaOptions

    assert main(["problems", "toy-parabola"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split()[:2] == ["toy-parabola", "multipoint_toys.parabola:make_problem"]
    rows = {line.split()[0]: line for line in out if line.startswith("  ")}
    assert set(rows) == set(ParabolaOptions.model_fields)
    assert rows["n_controls"].split()[1:7] == ["int", ">=", "1,", "<=", "10", "2"]
    assert rows["n_controls"].endswith("number of controls x1..xk")
    assert rows["noise_std"].split()[1:5] == ["float", ">=", "0", "0.02"]
    assert main(["problems", "emittance-lcls-sim"]) == 0
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines() if line.startswith("  ")}
    assert rows["minimiser.n_candidates"].split()[1:5] == ["int", ">=", "1", "256"]
    assert rows["observable"].split()[1:6] == ["'sigma'", "|", "'sigma2'", "|", "'log_sigma'"]
    assert "seed of the simulated measurement noise" in rows["seed"]
    assert main(["problems", "no-such"]) == 2 and "'no-such' is not installed" in capsys.readouterr().err


def test_a_problem_class_with_no_options_registers_as_it_is(distribution):
    """The README's way: a MultipointProblem class registered under its own name, no factory, no options."""
    import subprocess

    tmp_path = distribution(
        "my-optics",
        "my_optics",
        """
        import torch
        from multipoint import JointDomain, Measurements, MultipointProblem, ScanObjective, control, measurement

        class Focus(MultipointProblem):
            name = "focus"
            def __init__(self):
                self.domain = JointDomain([control("tilt", -1, 1), measurement("z", -2, 2)])
                self.observable_names = ("spot",)
                self.virtual_objective = ScanObjective(self.domain, lambda z, w: w[..., 0].amin(-1), points_per_dim=5)
            def measure(self, points):
                return Measurements(points[:, :1] ** 2 + 0.1)
    """,
        {"focus": "my_optics:Focus"},
    )
    code = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {str(tmp_path)!r})
        from multipoint.contract.registry import make_problem
        from multipoint.cli.main import main
        print(type(make_problem("focus")).__name__)
        try:
            make_problem("focus", tilt=1)
        except ValueError as e:
            print("REFUSED", e)
        main(["problems", "focus"])
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "Focus"
    assert lines[1] == "REFUSED problem 'focus': option 'tilt' = 1: not an option (there are none)"
    assert lines[-1] == "options: none"
