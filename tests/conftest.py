"""Shared fixtures: a small simulated orchard, built once per test session."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from slam_pr.sim.config import SimConfig, TrajectoryParams, WorldParams

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the CLI does: no spin-waiting threads

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


def run_pr_model(*args: str) -> subprocess.CompletedProcess:
    """``pr-model ARGS`` in a subprocess from the repository root, output captured."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "pr_model.cli", *args], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=120)

# The files that take minutes, costliest first (2026-12-23, 2 cores: 400, 300, 245, 220, 210 s).
# They run first: `make test` passes --no-loadscope-reorder, so pytest-xdist hands out files in
# this order instead of by their number of tests, which queued the odometry file (few tests, one
# of them six minutes long) last and left the other worker idle for its last minutes.
SLOW_FILES = ("test_odometry_submaps.py", "test_mapping.py", "test_scan_gaps.py", "test_pretrained.py",
              "test_training.py")


def pytest_collection_modifyitems(items) -> None:
    rank = {name: i for i, name in enumerate(SLOW_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: files stay whole, in order


def small_config(**overrides) -> SimConfig:
    """Two 12 m rows, two laps: every row driven both ways in about 90 m of path."""
    base = dict(world=WorldParams(kind="orchard", rows=2, row_length=12.0), trajectory=TrajectoryParams(laps=2))
    return SimConfig(**{**base, **overrides})


@pytest.fixture(scope="session")
def load_script():
    """load_script("bench_map") -> scripts/bench_map.py imported as a module (scripts/ is no package)."""
    import importlib.util

    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture
def slam_pr_cli(monkeypatch, capsys):
    """slam_pr_cli(*args, cwd=None) -> CompletedProcess(returncode, stdout, stderr): the console
    script's ``main`` (its one-line errors and exit status included) run in this process, which
    has torch and the rest imported already; a new interpreter costs 4-5 s a call."""
    import subprocess

    from slam_pr.cli import main

    def run(*args, cwd=None) -> subprocess.CompletedProcess:
        args = [str(a) for a in args]
        if cwd is not None:
            monkeypatch.chdir(cwd)
        monkeypatch.setenv("COLUMNS", "1000")  # rich wraps at 80 columns where there is no terminal
        capsys.readouterr()
        try:
            main(args)
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else int(e.code is not None)
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(args, code, out, err)

    return run


@pytest.fixture(scope="module")
def one_torch_thread():
    """Small torch problems run faster on one thread, and are immune to a busy machine."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def small_sim():
    from slam_pr.sim.sequence import Simulation

    return Simulation(small_config())


@pytest.fixture(scope="session")
def small_bag(tmp_path_factory):
    """A simulated ROS 1 bag of 30 scans with GNSS and ground truth, and its result."""
    from slam_pr.sim.sequence import simulate

    out = tmp_path_factory.mktemp("small_bag")
    return simulate(small_config(max_scans=30), out)


def raw_sweep(scan):
    """A simulated sweep as a driver delivers it: (points (N, 3) float64, per-point times (N,)),
    no-returns dropped."""
    import numpy as np

    r = scan.records.reshape(-1)
    r = r[np.isfinite(r["x"])]
    times = r["time"].astype(np.float64) if "time" in r.dtype.names else r["t"] * 1e-9  # Ouster: ns
    return np.stack([r["x"], r["y"], r["z"]], 1).astype(np.float64), times


def ate(poses, truth) -> float:
    """Position RMSE of (N, 4, 4) ``poses`` against ``truth`` after the best rigid alignment
    (Umeyama without scale)."""
    import numpy as np

    from slam_pr.evaluation.metrics import umeyama

    a = umeyama(poses[:, :3, 3], truth[:, :3, 3])
    return float(np.sqrt(np.mean(np.sum((poses[:, :3, 3] @ a[:3, :3].T + a[:3, 3] - truth[:, :3, 3]) ** 2, axis=1))))


def jittered(poses, seed: int, metres: float = 0.03, degrees: float = 0.3):
    """Each (4, 4) pose moved by its own random error (1-sigma per axis): the kind of error the
    odometry leaves from one scan to the next."""
    import numpy as np

    from slam_pr.geometry import rpy_to_matrix

    rng = np.random.default_rng(seed)
    out = poses.copy()
    for k in range(len(out)):
        e = np.eye(4)
        e[:3, :3] = rpy_to_matrix(*np.radians(rng.normal(0.0, degrees, 3)))
        e[:3, 3] = rng.normal(0.0, metres, 3)
        out[k] = out[k] @ e
    return out


def map_jittered(small_bag, out, slam_pr_cli, config: str | None = None):
    """``slam-pr map --odometry`` on the small bag into ``out``, the odometry its true poses (in
    the first scan's frame) with 3 cm / 0.3° of jitter per scan, ``config`` the YAML of
    ``--config``. Returns the finished command, the truth, the poses of odometry.tum and of
    trajectory.tum, and run.json."""
    import json

    from slam_pr.geometry import invert
    from slam_pr.io.tum import read_tum, write_tum

    stamps, truth = read_tum(small_bag.out_dir / "ground_truth.tum")
    truth = invert(truth[0]) @ truth
    out.mkdir(parents=True, exist_ok=True)
    given, args = out / "jittered.tum", []
    write_tum(given, stamps, jittered(truth, seed=3))
    if config is not None:
        (out / "map.yaml").write_text(config)
        args = ["--config", str(out / "map.yaml")]
    done = slam_pr_cli("map", str(small_bag.bag), "--out", str(out / "map"), "--odometry", str(given), *args, "-q")
    assert done.returncode == 0, done.stderr
    odometry, trajectory = (read_tum(out / "map" / name)[1] for name in ("odometry.tum", "trajectory.tum"))
    return done, truth, odometry, trajectory, json.loads((out / "map" / "run.json").read_text())


@pytest.fixture(scope="session")
def orchard_sweeps(small_sim):
    """The first 200 raw sweeps of the small orchard (the first row and the headland turn at its
    end): [(stamp, points (N, 3), per-point times (N,))], and the true poses in the first scan's
    frame."""
    from slam_pr.geometry import invert

    out = [(scan.stamp_ns, *raw_sweep(scan)) for scan, _ in zip(small_sim.sweeps(), range(200))]
    truth = invert(small_sim.poses[0]) @ small_sim.poses[: len(out)]
    return out, truth


def shifted_gnss_bag(src, dst, seconds: float):
    """A copy of the ROS 1 bag ``src`` at ``dst`` with its ``/gnss`` header stamps moved by
    ``seconds`` (a receiver on another clock); returns ``dst``."""
    from rosbags.rosbag1 import Reader, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    with Reader(src) as reader, Writer(dst) as writer:
        out = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store) for c in reader.connections}
        for c, t, raw in reader.messages():
            if c.topic == "/gnss":
                msg = store.deserialize_ros1(raw, c.msgtype)
                ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec + round(seconds * 1e9)
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 10**9)
                raw = store.serialize_ros1(msg, c.msgtype)
            writer.write(out[c.id], t, raw)
    return dst


@pytest.fixture(scope="session")
def hdl32():
    """The real HDL-32E pair of shared/realdata: (target, source) points without the no-returns at
    the origin, and the reference transform taking source into target; skipped without the data."""
    import numpy as np

    from slam_pr.io.scan_folder import read_scan_file

    pair = SHARED / "realdata" / "hdl32_pair"
    if not pair.is_dir():
        pytest.skip(f"no shared data at {pair}")
    clouds = [read_scan_file(pair / f"{name}.ply").points for name in ("target", "source")]
    clouds = [c[np.any(c != 0.0, axis=1)] for c in clouds]  # no-returns, should the reader keep them
    return clouds[0], clouds[1], np.loadtxt(pair / "T_target_source.txt")
