"""Several processes under `jax.distributed` (JAX's multi-controller runtime) run one sweep
together and get the same nodes, criteria and choices as one process alone.

Two CPU processes on localhost, each with 2 forced devices (a 4-device global mesh), stand in
for two hosts; the cross-process gathers use gloo. The baseline is the same sweep in one
process on the MuJoCo C backend (same model, contact code and signal; it agreed with the
two-process MJX run to 3e-12 in the criteria when measured, and an MJX baseline costs another
~2 minutes of compilation; tests/test_sharding.py compares sharded and unsharded MJX).
Nodes and criteria are compared in float64 to 1e-9.
"""

import os
import socket
import subprocess
import sys

import numpy as np
import pandas as pd
import yaml

SIMULATION = {"timestep": 0.001, "duration": 1.0, "sample_rate": 50.0, "settle_time": 0.2,
              "signal_seed": 0}
SWEEP = {
    "name": "dist",
    "reference": {"file": "ref.parquet"},
    "start": "thesis_initial",
    "simulation": SIMULATION | {"backend": "mjx"},
    "criterion": "new",
    "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"],
               "grid": {"Sp": {"values": [80000, 95000]}, "Ds": {"values": [0, 750]}}}],
    "loop": {"strategy": "pairwise", "max_passes": 1},
    "identify": False,
    "batch": {"chunk_size": 4},         # one trajectory per device
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env(devices: int) -> dict:
    return dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
                + f" --xla_force_host_platform_device_count={devices}",
                JAX_PLATFORMS="cpu", MJX_SHM_JAX_CACHE="off")


def _cmd(path, out, *extra):
    return [sys.executable, "-m", "mjx_shm", "sweep", str(path), "--out", str(out),
            "--no-progress", "--no-report", *extra]


def _nodes(folder):
    df = pd.read_parquet(folder / "nodes.parquet")
    return df.sort_values(["pass", "step", "node"]).reset_index(drop=True)


def test_two_processes_equal_one(tmp_path):
    from mjx_shm.search.evaluate import synthesize_reference
    from mjx_shm.sweep.config import simulation_spec

    synthesize_reference("thesis_grid", 0, 0.05, tmp_path / "ref.parquet",     # SYNTHETIC
                         simulation_spec(SIMULATION | {"backend": "mujoco"}))
    path = tmp_path / "dist.yaml"
    path.write_text(yaml.safe_dump(SWEEP, sort_keys=False))
    coord = f"localhost:{_free_port()}"
    procs = [subprocess.Popen(_cmd(path, tmp_path / "multi", "--coordinator", coord,
                                   "--num-processes", "2", "--process-id", str(i)),
                              env=_env(2), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True) for i in range(2)]
    logs = [p.communicate(timeout=900)[0] for p in procs]
    for i, p in enumerate(procs):
        assert p.returncode == 0, f"process {i}:\n{logs[i][-3000:]}"
    path_c = tmp_path / "dist_c.yaml"
    path_c.write_text(yaml.safe_dump(SWEEP | {"simulation": SIMULATION | {"backend": "mujoco"}},
                                     sort_keys=False))
    single = subprocess.run(_cmd(path_c, tmp_path / "single"), env=_env(1), text=True,
                            capture_output=True, timeout=900)
    assert single.returncode == 0, single.stderr[-3000:]

    one = _nodes(tmp_path / "single")
    primary, mirror = _nodes(tmp_path / "multi"), _nodes(tmp_path / "multi.process-1")
    grid = one[one["step"] == 0]
    assert len(grid) == 5 and grid["chosen"].sum() == 1      # 2x2 grid + the incumbent
    for got in (primary, mirror):
        assert got["node"].tolist() == one["node"].tolist()
        assert got["chosen"].tolist() == one["chosen"].tolist()
        assert got["diverged"].tolist() == one["diverged"].tolist()
        np.testing.assert_allclose(got["criterion"], one["criterion"], rtol=1e-9)
        for name in ("Sp", "Ds"):
            np.testing.assert_array_equal(got[name], one[name])
    assert np.ptp(one["criterion"]) > 1e-3 * one["criterion"].abs().max()   # the nodes differ
    final = [yaml.safe_load((tmp_path / f / "params.yaml").read_text())
             for f in ("single", "multi", "multi.process-1")]
    assert final[1] == final[0] and final[2] == final[0]
