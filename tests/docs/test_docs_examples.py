"""Every code example in docs/*.md is run: each ```python block in order, one namespace per file.

Shell examples (```bash lines starting ``multipoint``) are parsed by the real argument parser and their
problem names checked against the installed problems (running them all would take minutes). A file
marked ``<!-- docs-test: lcls-ioc -->`` gets the simulated LCLS IOC on a free loopback port. The plugin
guide's outside package is built from its blocks, installed into a temporary directory and discovered
through its entry point. ``docs/api.md`` must equal what ``python -m multipoint.cli.apidoc`` generates.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[2] / "docs"
FENCE = re.compile(r"^```(\w+)[^\n]*\n(.*?)^```", re.S | re.M)


def blocks(md: Path, lang: str) -> list[str]:
    return [body for tag, body in FENCE.findall(md.read_text()) if tag == lang]


def _doc_files():
    return sorted(p for p in DOCS.glob("*.md") if blocks(p, "python"))


def test_the_docs_exist():
    names = {p.name for p in DOCS.glob("*.md")}
    assert {"getting-started.md", "concepts.md", "emittance.md", "plugins.md", "api.md"} <= names


@pytest.fixture
def lcls_ioc(tmp_path):
    """The simulated LCLS IOC (caproto) on free loopback ports, stopped by its pid afterwards."""
    import epics
    from multipoint_emittance.machine import ca_env

    port, repeater = ca_env.free_port(), ca_env.free_port()
    cmd = [
        sys.executable,
        "-m",
        "multipoint_emittance.machine.ioc_cli",
        "--machine",
        "lcls",
        "--port",
        str(port),
        "--repeater-port",
        str(repeater),
        "--backend",
        "analytic",
        "--ramp-delay",
        "0.01",
    ]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"}
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("READY"), line
        saved = {k: os.environ.get(k) for k in ca_env.client_env(port, repeater)}
        ca_env.apply(ca_env.client_env(port, repeater))
        epics.ca.clear_cache()
        yield
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    epics.ca.clear_cache()


@pytest.mark.parametrize("md", _doc_files(), ids=lambda p: p.name)
def test_python_examples_run(md, tmp_path, monkeypatch, request):
    if "<!-- docs-test: lcls-ioc -->" in md.read_text():
        request.getfixturevalue("lcls_ioc")
    import torch

    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # many small ops on a shared machine
    namespace: dict = {"__name__": f"docs_{md.stem.replace('-', '_')}"}
    try:
        for i, code in enumerate(blocks(md, "python")):
            exec(compile(code, f"{md.name}[python block {i + 1}]", "exec"), namespace)
    finally:
        torch.set_num_threads(threads)


def _commands():
    for md in sorted(DOCS.glob("*.md")):
        for body in blocks(md, "bash"):
            for line in body.splitlines():
                if line.startswith("multipoint "):
                    yield pytest.param(line, id=f"{md.name}: {line[:60]}")


@pytest.mark.parametrize("line", list(_commands()))
def test_shell_commands_parse(line):
    from multipoint.cli.main import build_parser
    from multipoint.contract import registry

    argv = shlex.split(line)[1:]
    args = build_parser().parse_args(argv)  # exits on a bad flag or value
    if args.command == "run":
        known = set(registry.available_problems()) | {"focus-spot"}  # the plugin guide's own package
        assert args.problem in known


def test_outside_package_from_the_plugin_guide(tmp_path):
    """The guide's pyproject and module, installed elsewhere, appear in `multipoint problems` and build."""
    md = DOCS / "plugins.md"
    toml = [b for b in blocks(md, "toml") if "[build-system]" in b]
    module = [b for b in blocks(md, "python") if "def make_problem" in b]
    assert len(toml) == 1 and len(module) == 1
    src = tmp_path / "multipoint-focus"
    (src / "multipoint_focus").mkdir(parents=True)
    (src / "pyproject.toml").write_text(toml[0])
    (src / "multipoint_focus" / "__init__.py").write_text(module[0])
    target = tmp_path / "site"
    pip = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "--target",
            str(target),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert pip.returncode == 0, pip.stderr
    env = {**os.environ, "PYTHONPATH": str(target)}
    script = (
        "from multipoint.cli.main import main; from multipoint.contract.registry import make_problem; import sys;"
        "main(['problems']); p = make_problem('focus-spot', seed=3); print('BUILT', p.name, p.domain.d)"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert re.search(r"^focus-spot\s+multipoint_focus:make_problem\s+\(multipoint-focus\)$", out.stdout, re.M)
    assert "BUILT focus-spot 2" in out.stdout


def test_api_reference_is_up_to_date():
    from multipoint.cli.apidoc import build

    assert (DOCS / "api.md").read_text() == build(), "regenerate: python -m multipoint.cli.apidoc > docs/api.md"
