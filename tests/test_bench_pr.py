"""scripts/bench_pr.py --quick end to end in a subprocess: the JSON and Markdown it writes.

This checks that the benchmark runs and reports what the README quotes, not how fast anything
is (no timing goal is asserted: the machine is shared).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "bench_pr.py"
MODELS = {"spvsoap3d", "logg3d", "pointnetvlad", "overlap_transformer", "scancontext"}


def positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench_pr")
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--threads", "1", "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads((out / "bench_pr.json").read_text()), (out / "bench_pr.md").read_text(), proc.stdout


def test_every_registered_model_has_a_positive_finite_median(report):
    res, _, _ = report
    timed = [r for r in res["describe"] if not r.get("skipped")]
    assert {r["model"] for r in timed} >= MODELS
    for r in timed:
        assert positive(r["median_ms"]) and positive(r["min_ms"]) and positive(r["cpu_ms"]), r
        assert r["min_ms"] <= r["median_ms"] <= r["max_ms"]
        assert isinstance(r["pass"], bool) and r["pass"] == (r["median_ms"] <= res["target_ms"])
        assert r["repeats"] == res["settings"]["repeats"]
        if r["model"] != "scancontext":  # a network: its two parts are timed too
            assert positive(r["preprocess_ms"]) and positive(r["forward_ms"])
    assert res["describe"][0]["model"] == "spvsoap3d" and res["target_ms"] == 100.0


def test_default_model_row_is_timed_or_says_why_not(report):
    res, md, _ = report
    default = [r for r in res["describe"] if r["label"].startswith("default model")]
    assert len(default) == 1
    if default[0].get("skipped"):
        assert default[0]["skipped"] == "default weights not present"
        assert "default weights not present" in md
    else:
        assert positive(default[0]["median_ms"])


def test_spconv_is_compared_or_reported_absent(report):
    res, md, stdout = report
    s = res["spconv"]
    if s["available"]:
        assert positive(s["ours_ms"]) and positive(s["spconv_ms"]) and positive(s["ratio"]) and positive(s["cpu_ratio"])
        assert s["ratio"] == pytest.approx(s["ours_ms"] / s["spconv_ms"])
        assert s["max_abs_diff"] < 1e-3  # the same layers and weights
        assert "ours/spconv" in md
    else:
        assert "spconv is absent" in s["note"] and "spconv is absent" in stdout


def test_both_training_modes_report_throughput_and_peak_memory(report):
    res, md, _ = report
    rows = {t["mode"]: t for t in res["training"]}
    assert set(rows) == {"lazy", "batch_hard"}
    for t in rows.values():
        assert "error" not in t, t
        assert positive(t["tuples_per_s"]) and positive(t["clouds_per_s"]) and positive(t["step_s_median"])
        assert positive(t["cpu_s_median"]) and len(t["step_s"]) == t["warmup_steps"] + t["steps"]
        assert positive(t["peak_rss_mb"]) and t["peak_rss_mb"] >= t["baseline_rss_mb"] > 0
        assert all(math.isfinite(x) for x in t["loss"])
    assert rows["lazy"]["clouds_per_tuple"] == 2 + res["settings"]["negatives"]
    assert rows["batch_hard"]["clouds_per_tuple"] == 2


def test_markdown_has_the_readme_tables(report):
    res, md, stdout = report
    assert "| model | settings | median ms |" in md and "| training mode |" in md
    for r in res["describe"]:
        assert f"| {r['label']} |" in md
    assert res["input"]["points"] == res["settings"]["points"] and res["input"]["scans"] > 0
    assert "PASS" in stdout or "FAIL" in stdout
