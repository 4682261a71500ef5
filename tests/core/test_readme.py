"""The README's "define your own multipoint problem" example runs as written, and finds the optimum."""

import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_python_example_runs(tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "the README has no python example"
    script = tmp_path / "example.py"
    script.write_text("import torch\ntorch.set_num_threads(1)\n" + "\n".join(blocks))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    tilt = float(re.search(r"best tilt: ([-0-9.]+) mrad", out.stdout).group(1))
    assert abs(tilt - 0.3) < 0.15, out.stdout


def test_the_readme_results_are_the_ones_bench_headline_generates():
    import importlib.util

    spec = importlib.util.spec_from_file_location("headline", README.parent / "bench" / "headline.py")
    headline = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(headline)
    block = headline.render()
    assert block in README.read_text(), "regenerate: python bench/headline.py --write"
    assert len(README.read_text()) <= 8000  # a screen and a half of reading


def test_every_bench_script_is_in_the_bench_readme():
    text = (README.parent / "bench" / "README.md").read_text()
    for script in sorted((README.parent / "bench").glob("*.py")):
        if script.name != "paper_outputs.py":  # paper.py's outputs module
            assert f"`{script.name}`" in text, script.name
