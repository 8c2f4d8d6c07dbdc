"""The benchmark suite's --quick smoke run (issue: CI executes it); timing is not asserted."""
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_benchmark_suite_quick(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-m", "benchmarks", "--quick", "--devices", "cpu", "--out", str(tmp_path)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    suite = json.loads((tmp_path / "suite.json").read_text())
    assert suite["sweeps"]["faces"] and suite["sweeps"]["resolution"] and suite["train_view"]
    assert (tmp_path / "suite_encode.json").exists() and (tmp_path / "suite.md").exists()
    # the baselines ran on the same inputs and agree with the Warp kernels
    decode = json.loads((tmp_path / "decode_cpu.json").read_text())
    assert all(r["nms_seeds_equal"] for r in decode["rows"])
    sssp = json.loads((tmp_path / "sssp_cpu.json").read_text())
    for r in sssp["rows"]:
        assert r["devices"]["cpu"]["max_rel_dist_err"] < 1e-5
        if r["mode"] == "uniform":       # random weights: no exact ties
            assert r["devices"]["cpu"]["owners_equal_frac"] == 1.0
