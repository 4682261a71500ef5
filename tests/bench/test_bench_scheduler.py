"""``bench/paper.py --scheduler ADDRESS``: the benchmark on an existing Dask cluster.

The scheduler and its worker are started with Dask's own command line, as separate processes outside the
repository: like a cluster on other machines, they can import the installed packages but not ``bench/``.
"""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))

import paper  # noqa: E402

# the runs: one seed of Multipoint-BAX and Nelder-Mead on toy-parabola, small budgets
RUN_ARGS = [
    "--problems",
    "toy-parabola",
    "--noise",
    "0.05",
    "--seeds",
    "1",
    "--seed-offset",
    "1",
    "--algorithms",
    "bax",
    "nm",
    "--bax-budget",
    "12",
    "--bax-initial",
    "6",
    "--bax-samples",
    "8",
    "--baseline-budget",
    "60",
]


def _wait_for(path: Path, proc: subprocess.Popen, what: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert proc.poll() is None, f"the {what} exited with {proc.returncode}"
        assert time.monotonic() < deadline, f"the {what} wrote no {path.name} in {timeout} s"
        time.sleep(0.2)


def _workers(address: str) -> list[str]:
    from distributed import Client

    with Client(address, timeout=60) as client:
        client.wait_for_workers(2, timeout=120)
        return list(client.scheduler_info()["workers"])


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A Dask scheduler on loopback and two single-threaded worker processes (under nannies that restart them);
    yields the scheduler's address. A task whose worker dies fails at once (no retries), as an OOM-killed run
    that would be killed again would."""
    where = tmp_path_factory.mktemp("cluster")
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES="0")
    scheduler_file = where / "scheduler.json"
    common = dict(cwd=where, env=env, stdout=subprocess.DEVNULL, stderr=(where / "log").open("w"))
    scheduler = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "dask",
            "scheduler",
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--no-dashboard",
            "--scheduler-file",
            str(scheduler_file),
        ],
        **common,
    )
    processes = [scheduler]
    try:
        _wait_for(scheduler_file, scheduler, "scheduler")
        processes.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "dask",
                    "worker",
                    "--scheduler-file",
                    str(scheduler_file),
                    "--nworkers",
                    "2",
                    "--nthreads",
                    "1",
                    "--no-dashboard",
                ],
                **common,
            )
        )
        address = json.loads(scheduler_file.read_text())["address"]
        _workers(address)
        yield address
    finally:
        for proc in reversed(processes):
            proc.terminate()
            proc.wait(timeout=60)


def test_runs_go_to_the_existing_cluster_and_match_runs_made_here(cluster, tmp_path):
    address = cluster
    workers = set(_workers(address))
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "paper.py"),
            *RUN_ARGS,
            "--scheduler",
            address,
            "--out",
            str(tmp_path),
            "--name",
            "ext",
            "--no-figures",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = {r["key"]: r for r in json.loads((tmp_path / "ext.json").read_text())["runs"]}
    assert set(runs) == {f"{a}/toy-parabola/noise=0.05/seed=1" for a in ("bax", "nm")}
    # every run ran on the cluster's workers, not on a local cluster of the benchmark's own
    assert {r["ran_on"]["worker"] for r in runs.values()} <= workers

    # a seeded run is the same wherever it runs: the same specs run in this process give the same curves
    import torch

    threads = torch.get_num_threads()
    try:
        here = [paper.run_one(spec) for spec in paper.build_specs(paper.parse(RUN_ARGS))]
    finally:
        torch.set_num_threads(threads)  # run_one sets one thread, as in a worker
    assert {r["key"] for r in here} == set(runs)
    for r in here:
        remote = runs[r["key"]]
        assert r["ran_on"]["worker"] is None
        assert r["measurements"] == remote["measurements"], r["key"]
        assert r["ratio"] == pytest.approx(remote["ratio"], rel=1e-9, abs=0), r["key"]


def test_a_scheduler_that_does_not_answer_is_a_clear_error(tmp_path):
    import socket

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "paper.py"),
            *RUN_ARGS,
            "--scheduler",
            address,
            "--scheduler-timeout",
            "2",
            "--out",
            str(tmp_path),
            "--name",
            "none",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert proc.returncode == 1
    assert proc.stderr.startswith(f"--scheduler '{address}': no Dask scheduler answered within 2 s"), proc.stderr
    assert "Traceback" not in proc.stderr and not list(tmp_path.iterdir())  # nothing ran, nothing written


def test_a_run_whose_worker_dies_is_listed_the_others_finish_and_resume_runs_it_again(cluster, tmp_path):
    import signal

    from distributed import Client

    args = [
        sys.executable,
        str(ROOT / "bench" / "paper.py"),
        "--problems",
        "toy-parabola",
        "--noise",
        "0.05",
        "--seeds",
        "2",
        "--algorithms",
        "bax",
        "--bax-budget",
        "14",
        "--bax-initial",
        "6",
        "--bax-samples",
        "8",
        "--scheduler",
        cluster,
        "--out",
        str(tmp_path),
        "--name",
        "killed",
        "--no-figures",
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    bench = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    with Client(cluster, timeout=60) as client:  # a worker dies mid-run, as if the kernel killed it for memory
        deadline = time.monotonic() + 300
        while sum(len(keys) for keys in client.processing().values()) < 2:  # one run on each worker
            assert bench.poll() is None and time.monotonic() < deadline, "the two runs did not start"
            time.sleep(0.05)
        held = {w: keys for w, keys in client.processing().items() if keys}
        assert sorted(len(keys) for keys in held.values()) == [1, 1], held
        victim = sorted(held)[0]
        (pid,) = client.run(os.getpid, workers=[victim]).values()
        os.kill(pid, signal.SIGKILL)
    out, err = bench.communicate(timeout=600)
    assert bench.returncode == 1, err[-3000:]
    data = json.loads((tmp_path / "killed.json").read_text())
    (failure,) = data["failed"]
    assert failure["error"].startswith("KilledWorker") and "FAILED: KilledWorker" in out
    (done,) = data["runs"]  # the other seed ran on, on the other worker
    assert {failure["key"], done["key"]} == {f"bax/toy-parabola/noise=0.05/seed={s}" for s in (0, 1)}
    assert "1 of 2 runs failed" in err and "--resume" in err
    assert failure["key"] in (tmp_path / "killed_table.md").read_text()

    again = subprocess.run([*args, "--resume"], capture_output=True, text=True, env=env, timeout=600, cwd=ROOT)
    assert again.returncode == 0, again.stderr[-3000:]
    data = json.loads((tmp_path / "killed.json").read_text())
    assert "failed" not in data and {r["key"] for r in data["runs"]} == {failure["key"], done["key"]}
    assert [r for r in data["runs"] if r["key"] == done["key"]] == [done]  # kept, not run again
