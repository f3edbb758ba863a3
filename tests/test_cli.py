"""The command line: instant help, clear one-line errors with a non-zero exit, no tracebacks."""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml


def run_cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "slam_pr.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_help_imports_nothing_heavy():
    code = (
        "import sys; import slam_pr.cli as c; "
        "heavy = [m for m in ('open3d', 'torch', 'rosbags', 'kiss_icp', 'gtsam', 'matplotlib') if m in sys.modules]; "
        "print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    assert run_cli("--help").returncode == 0


@pytest.mark.parametrize("module, name", [("slam_pr.cli", "slam-pr"), ("pr_model.cli", "pr-model")])
def test_both_commands_print_the_installed_version(module, name):
    """A bug report quotes ``--version``: it must be the version pip installed, not a stale constant."""
    from importlib.metadata import version

    res = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"{name} {version('slam-pr')}"


def test_simulate_then_info(tmp_path):
    out = tmp_path / "run"
    res = run_cli("simulate", "--out", str(out), "--rows", "2", "--row-length", "10", "--max-scans", "5", "--quiet")
    assert res.returncode == 0, res.stderr
    bag = out / "orchard_vlp32.bag"
    assert bag.is_file() and (out / "ground_truth.tum").is_file()
    info = run_cli("info", str(bag))
    assert info.returncode == 0, info.stderr
    assert "sensor_msgs/msg/PointCloud2" in info.stdout and "point cloud topic: /points" in info.stdout


def test_config_file_and_flags(tmp_path):
    cfg = tmp_path / "sim.yaml"
    cfg.write_text(yaml.safe_dump({"world": {"kind": "polytunnel", "rows": 2, "row_length": 8.0}, "max_scans": 3}))
    res = run_cli("simulate", "--config", str(cfg), "--sensor", "os16", "--foliage", "0.25", "--out", str(tmp_path / "o"), "-q")
    assert res.returncode == 0, res.stderr
    saved = yaml.safe_load((tmp_path / "o" / "simulation.yaml").read_text())["config"]
    assert saved["world"]["kind"] == "polytunnel" and saved["sensor"]["name"] == "os16" and saved["max_scans"] == 3
    assert saved["world"]["foliage"] == 0.25 and saved["world"]["rows"] == 2
    assert "foliage" in res.stdout and "0.25" in res.stdout  # the summary names a season other than full leaf
    bad = run_cli("simulate", "--foliage", "1.5", "--out", str(tmp_path / "bad"), "-q")
    assert bad.returncode != 0 and "foliage" in bad.stderr and "Traceback" not in bad.stderr


def test_a_sequences_simulation_yaml_reproduces_it(tmp_path):
    first = tmp_path / "first"
    res = run_cli("simulate", "--world", "greenhouse", "--rows", "2", "--row-length", "8", "--seed", "5",
                  "--max-scans", "4", "--out", str(first), "-q")
    assert res.returncode == 0, res.stderr
    again = run_cli("simulate", "--config", str(first / "simulation.yaml"), "--out", str(tmp_path / "again"), "-q")
    assert again.returncode == 0, again.stderr
    assert (tmp_path / "again" / "ground_truth.tum").read_text() == (first / "ground_truth.tum").read_text()
    assert (tmp_path / "again" / "greenhouse_vlp32.bag").read_bytes() == (first / "greenhouse_vlp32.bag").read_bytes()


def test_unknown_config_key_is_an_error(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("world:\n  kind: orchard\n  row_lenght: 20\n")
    res = run_cli("simulate", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert res.returncode == 1
    assert "row_lenght" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_a_map_config_of_before_the_gnss_section_still_reads(tmp_path):
    """A map's config.yaml from before 2026-12-22 holds the lever arm as graph.gnss_lever_arm_m:
    export and evaluate read such folders, so the old name is read as gnss.lever_arm_m."""
    from slam_pr.config_io import load_model
    from slam_pr.errors import ConfigError
    from slam_pr.mapping.config import MapConfig

    old = tmp_path / "config.yaml"
    old.write_text("graph:\n  gnss: true\n  gnss_lever_arm_m: [0.5, 0.0, 0.3]\n")
    cfg = load_model(MapConfig, old)
    assert cfg.gnss.lever_arm_m == (0.5, 0.0, 0.3) and cfg.graph.gnss
    old.write_text("graph:\n  gnss_lever_arm_m: [0.5, 0.0, 0.3]\ngnss:\n  lever_arm_m: [0.5, 0.0, 0.3]\n")
    with pytest.raises(ConfigError, match="old name of gnss.lever_arm_m"):
        load_model(MapConfig, old)


def test_a_nan_or_infinite_setting_is_an_error(tmp_path):
    for value in (".nan", ".inf"):
        cfg = tmp_path / "bad.yaml"
        cfg.write_text(f"trajectory:\n  row_speed: {value}\n")
        res = run_cli("simulate", "--config", str(cfg), "--out", str(tmp_path / "o"))
        assert res.returncode == 1 and "Traceback" not in res.stderr
        assert "trajectory.row_speed: Input should be a finite number" in res.stderr


def test_a_setting_given_twice_is_an_error_not_last_wins(tmp_path):
    cfg = tmp_path / "twice.yaml"
    cfg.write_text("trajectory:\n  laps: 1\n  laps: 3\n")
    res = run_cli("simulate", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert "not valid YAML, line 3" in res.stderr and "'laps' is given twice" in res.stderr


def test_corrupt_bag_gives_one_clear_line(tmp_path):
    bag = tmp_path / "broken.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 8)
    res = run_cli("info", str(bag))
    assert res.returncode == 1
    assert "broken.bag" in res.stderr and "Traceback" not in res.stderr
    debug = run_cli("--debug", "info", str(bag))
    assert debug.returncode != 0 and "Traceback" in debug.stderr


def test_an_error_is_one_line_that_holds_its_whole_path(tmp_path):
    """However long the path, and whatever brackets it holds (rich markup), the error is one
    line with the path as it is: a user can copy it, and a log grep finds it."""
    folder = tmp_path / ("a_long_folder_name_for_a_field_day_" * 3) / "run [lap 2]"
    folder.mkdir(parents=True)
    bag = folder / "broken.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 8)
    res = run_cli("info", str(bag))
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bag) in lines[0], res.stderr


def test_missing_file(tmp_path):
    res = run_cli("info", str(tmp_path / "nope.bag"))
    assert res.returncode == 1 and "nope.bag" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.parametrize("command", ["map", "export"])
def test_an_input_refused_before_work_starts_prints_no_progress_bar(tmp_path, slam_pr_cli, command):
    """The progress bar is drawn from the first scan on: an input refused first (a missing bag;
    for export, a folder that is no map) gives its error line alone, not below an empty bar."""
    args = ["--map", tmp_path] if command == "export" else []
    res = slam_pr_cli(command, tmp_path / "nope.bag", "--out", tmp_path / "out", *args)
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {tmp_path}"), res.stderr


def test_info_on_a_bag_without_messages_says_it_is_empty(tmp_path):
    """A bag with no message at all, or a point-cloud topic with none, is summarised (duration
    0 s, the empty topic named as such) with exit status 0: it is a readable bag, not an error."""
    from rosbags.rosbag1 import Writer

    from slam_pr.io.bag_writer import BagWriter

    nothing = tmp_path / "nothing.bag"
    with BagWriter(nothing, "ros1"):
        pass
    no_scans = tmp_path / "no scans.bag"
    with Writer(no_scans) as writer:
        writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=BagWriter(no_scans, "ros1").typestore)
    for bag, expected in ((nothing, ["time:     empty (no messages, duration 0 s)", "topics:   none",
                                     "point cloud topic: none"]),
                          (no_scans, ["time:     empty (no messages, duration 0 s)",
                                      "point cloud topic: /points (no messages)"])):
        res = run_cli("info", str(bag))
        assert res.returncode == 0 and not res.stderr, res.stderr
        lines = res.stdout.splitlines()
        assert all(line in lines for line in expected), res.stdout


def test_evaluate_takes_its_reference_from_tf_between_two_frames(tmp_path):
    """Poses of base_link in map on /tf are a reference like Odometry: the same drive seen from
    another frame has no error, and the bag's other transforms are not mixed in. Frames with no
    transform between them are one line naming the bag and both frames, and exit status 1."""
    import json

    import numpy as np

    from slam_pr.geometry import pose_matrix, rpy_to_matrix
    from slam_pr.io.bag_writer import BagWriter
    from slam_pr.io.tum import write_tum

    n = 30
    stamps = 1_700_000_000_000_000_000 + 100_000_000 * np.arange(n)
    yaw = np.radians(np.linspace(0.0, 90.0, n))  # a quarter circle of 10 m radius
    truth = pose_matrix(np.stack([10 * np.sin(yaw), 10 * (1 - np.cos(yaw)), 0 * yaw], 1), rpy_to_matrix(0, 0, yaw))
    (tmp_path / "map").mkdir()
    write_tum(tmp_path / "map" / "trajectory.tum", stamps, pose_matrix([5.0, -3.0, 1.0], rpy_to_matrix(0, 0, 1.0)) @ truth)
    bag = tmp_path / "tf.bag"
    with BagWriter(bag, "ros1") as writer:
        for stamp, pose in zip(stamps, truth):
            writer.write_tf("/tf", int(stamp), "map", "base_link", pose)
            writer.write_tf("/tf", int(stamp), "base_link", "lidar", pose_matrix([0.0, 0.0, 1.5], np.eye(3)))

    res = run_cli("evaluate", str(tmp_path / "map"), "-r", str(bag), "--reference-tf", "map", "base_link",
                  "-o", str(tmp_path / "report"))
    assert res.returncode == 0, res.stderr
    ev = json.loads((tmp_path / "report" / "evaluation.json").read_text())
    assert ev["reference"]["source"] == "tf2_msgs/TFMessage map -> base_link" and ev["reference"]["records"] == n
    assert ev["alignment"] == "SE(3)" and ev["headline"]["ate_after_m"] < 1e-6

    res = run_cli("evaluate", str(tmp_path / "map"), "-r", str(bag), "--reference-tf", "map", "odom")
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 1 and len(lines) == 1, res.stderr
    assert str(bag) in lines[0] and "no transform from map to odom" in lines[0] and "map -> base_link" in lines[0]


def test_the_map_summary_names_a_heading_drift_the_loops_measured_and_is_silent_otherwise() -> None:
    from slam_pr.cli import _heading_drift

    assert _heading_drift({"deg_per_sqrt_m": 0.1, "configured": 0.1, "measured_from_loops": 0}) == {}
    row = _heading_drift({"deg_per_sqrt_m": 0.5163, "configured": 0.1, "measured_from_loops": 14})
    assert list(row) == ["odometry heading drift"]
    text = row["odometry heading drift"]
    assert "0.52° per √m" in text and "14 loops" in text and "graph.odom_rot_sigma_deg_per_sqrt_m" in text
