"""scripts/bench_suite.py: --quick end to end in a subprocess on one tiny sequence and three cheap
systems (the JSON and Markdown rows and their fields, the evaluation report), and its settings
(sizes, folders, mapping configs, the SPVSoAP3D skip) in process.

No timing goal is asserted: the machine is shared. SPVSoAP3D is left out of the end-to-end run
(once its default weights ship it is no longer cheap on a CPU); its skip is checked in process.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "bench_suite.py"
SEQUENCE = "orchard-os16"  # the cheapest sensor to simulate, and the merged (ON23) descriptor input
SYSTEMS = ["kiss-icp", "slam-pr-scancontext", "kiss-slam"]


@pytest.fixture(scope="module")
def suite(load_script):
    return load_script("bench_suite")


def positive(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def count(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x >= 0


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    work = tmp_path_factory.mktemp("bench_suite")
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--sequences", SEQUENCE, "--systems", *SYSTEMS,
                           "--work", str(work), "--timeout", "120"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return work, json.loads((work / "bench_suite.json").read_text()), (work / "bench_suite.md").read_text(), proc.stdout


def test_every_system_has_a_row_with_sane_figures(run):
    _, res, _, _ = run
    rows = {r["system"]: r for r in res["rows"]}
    assert list(rows) == SYSTEMS and all(r["sequence"] == SEQUENCE for r in res["rows"])
    for name, r in rows.items():
        if name == "kiss-slam" and importlib.util.find_spec("kiss_slam") is None:  # an optional extra
            assert r["status"] == "skipped" and "kiss-slam not installed" in r["error"], r
            continue
        assert r["status"] == "ok", r
        assert positive(r["ate_before_m"]) and positive(r["ate_after_m"]), r
        assert r["ate_after_m"] <= r["ate_max_m"]
        assert positive(r["time_s"]) and positive(r["x_kiss_icp"]) and positive(r["peak_memory_mb"]), r
        assert r["scans"] == res["sequences"][SEQUENCE]["sequence"]["scans"] == 120
        if name == "kiss-icp":
            assert r["loops_accepted"] is None and r["false_loops"] is None
            assert r["x_kiss_icp"] == pytest.approx(1.0) and r["ate_before_m"] == r["ate_after_m"]
        else:
            assert count(r["loops_accepted"]) and count(r["false_loops"]), r
            assert r["false_loops"] <= r["loops_accepted"]
        assert r["x_kiss_icp"] == pytest.approx(r["time_s"] / rows["kiss-icp"]["time_s"], rel=1e-2)


def test_ours_matches_slam_pr_evaluate_and_uses_merged_submaps(run):
    from slam_pr.evaluation import evaluate_run

    _, res, _, _ = run
    seq = res["sequences"][SEQUENCE]
    r = seq["systems"]["slam-pr-scancontext"]
    map_dir = Path(r["trajectory"]).parent
    ev = evaluate_run(map_dir, seq["sequence"]["ground_truth"], write_report=False)
    row = next(x for x in res["rows"] if x["system"] == "slam-pr-scancontext")
    assert row["ate_after_m"] == pytest.approx(ev.ate_after) and row["ate_before_m"] == pytest.approx(ev.ate_before)
    assert row["loops_accepted"] == ev.loops.accepted and row["false_loops"] == ev.loops.false_accepted
    import yaml

    used = yaml.safe_load((map_dir / "config.yaml").read_text())
    assert used["submaps"]["descriptor_input"] == "merged" and used["descriptor"]["model"] == "scancontext"
    assert used["candidates"]["same_segment"] is True
    assert seq["sequence"]["sensor"] == "os16" and seq["sequence"]["world"] == "orchard"


def test_markdown_table_and_evaluation_report(run):
    work, res, md, stdout = run
    table = [ln for ln in md.splitlines() if ln.startswith("| ")]
    header, body = table[0], table[1:]
    assert "ATE before m" in header and "false loops" in header and "x KISS-ICP" in header and "peak MB" in header
    assert len(body) == len(SYSTEMS)
    assert all(ln.count("|") == header.count("|") for ln in body)
    assert "OS-16" in body[0] and "KISS-SLAM" in body[-1]
    assert "| sequence | system |" in stdout  # the table is printed too
    rep = res["report"]
    assert rep["system"] == "slam-pr-scancontext" and rep["sequence"] == SEQUENCE
    for name in ("report.md", "evaluation.json", "top_view.png", "translation_error.png"):
        assert (work / "report" / name).is_file(), name


def test_sizes_folders_and_quick(suite):
    from slam_pr.sim.config import SimConfig

    sizes = suite.sizes(["orchard-vlp32", "polytunnel-vlp32"], False,
                        ["orchard-vlp32:rows=2,row_length=20", "all:max_scans=300"])
    assert sizes["orchard-vlp32"] == {"rows": 2, "row_length": 20.0, "laps": 2, "max_scans": 300}
    assert sizes["polytunnel-vlp32"] == {"rows": None, "row_length": None, "laps": 2, "max_scans": 300}
    assert suite.folder_name("orchard-vlp32", suite.DEFAULT_SIZE) == "orchard-vlp32"
    assert suite.folder_name("orchard-vlp32", sizes["orchard-vlp32"]) == "orchard-vlp32_rows2_len20_max300"
    quick = suite.sizes(["greenhouse-os64"], True, [])["greenhouse-os64"]
    assert quick == suite.QUICK_SIZE
    with pytest.raises(ValueError):
        suite.parse_size("orchard-vlp32:speed=3")
    with pytest.raises(ValueError):
        suite.parse_size("vineyard:rows=3")
    cfg = suite.sim_config("greenhouse-os64", suite.DEFAULT_SIZE).resolved()
    assert (cfg.world.kind, cfg.sensor.name, cfg.gnss.mode, cfg.trajectory.laps) == ("greenhouse", "os64", "none", 2)
    assert suite.sim_config("orchard-vlp32", suite.DEFAULT_SIZE).model_dump() == SimConfig().model_dump()


def test_mapping_configs_and_the_spvsoap3d_skip(suite):
    from pr_model.checkpoint import PRETRAINED
    from slam_pr.mapping.config import MapConfig

    assert suite.map_config("kiss-icp", "orchard-vlp32") is None
    spv = suite.map_config("slam-pr-spvsoap3d", "orchard-vlp32")
    assert spv.descriptor.model == "spvsoap3d" and spv.descriptor.weights is None
    assert spv.submaps.descriptor_input == MapConfig().submaps.descriptor_input
    assert suite.map_config("slam-pr-scancontext", "orchard-os16").submaps.descriptor_input == "merged"
    glob = suite.map_config("slam-pr-global", "orchard-vlp32")
    assert glob.candidates.same_segment is False and glob.descriptor.model == MapConfig().descriptor.model
    assert suite.skip_reason(spv) == (None if PRETRAINED.is_file() else "skipped: default weights missing")
    assert suite.skip_reason(suite.map_config("slam-pr-scancontext", "orchard-vlp32")) is None
