"""The README's Python API examples run as written, on a small simulated bag.

Each ```python block of the README's two API sections is executed in order in one namespace, in
a folder holding the files they name (``field.bag``, ``rows.geojson``, ``segments.json``,
``map.yaml``); the placeholders they leave to the reader (``scans``, ``T_frame_map``) are bound to
that bag's scans and first ground-truth pose. So a renamed function, argument or attribute in
the API breaks this test, not a user's first script.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import yaml

from slam_pr.io.bag import open_bag
from slam_pr.io.reference import read_odometry
from slam_pr.mapping.config import MapConfig

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_blocks(section: str) -> list[str]:
    """The ```python blocks between the heading ``section`` and the next heading of its level or above."""
    lines = README.read_text(encoding="utf-8").splitlines()
    level = len(section.split(" ")[0])
    start = lines.index(section)
    blocks, block, fenced = [], None, False
    for line in lines[start + 1 :]:
        if line.startswith("```"):
            fenced = not fenced
            if block is not None:
                blocks.append("\n".join(block) + "\n")
            block = [] if fenced and line == "```python" else None
        elif block is not None:
            block.append(line)
        elif not fenced and re.match(rf"#{{1,{level}}} ", line):
            break
    return blocks


def test_the_mapping_api_examples_run_as_written(small_bag, tmp_path, monkeypatch) -> None:
    blocks = readme_blocks("### Python API (no CLI needed)")
    assert len(blocks) == 3, "the README's mapping API examples changed: update this test's setup"
    out = Path(small_bag.bag).parent
    shutil.copy(small_bag.bag, tmp_path / "field.bag")
    shutil.copy(out / "segments.geojson", tmp_path / "rows.geojson")
    shutil.copy(out / "segments.json", tmp_path / "segments.json")
    (tmp_path / "map.yaml").write_text(yaml.safe_dump(MapConfig().model_dump(mode="json"), sort_keys=False))
    with open_bag(tmp_path / "field.bag") as bag:
        scans = list(bag)
        _, truth = read_odometry(bag, "/ground_truth")
    monkeypatch.chdir(tmp_path)
    namespace = {"scans": scans, "T_frame_map": truth[0]}
    exec(compile(blocks[0], "README: Python API, mapping", "exec"), namespace)  # noqa: S102
    first = namespace["result"]
    assert len(first.poses) == len(scans) and first.counts["scans"] == len(scans)
    assert namespace["refined"].poses.shape == first.poses.shape and len(namespace["refined"].rounds) == 2
    exec(compile(blocks[1], "README: Python API, segments file", "exec"), namespace)  # noqa: S102
    assert namespace["lc"].segments is namespace["segments"]
    exec(compile(blocks[2], "README: Python API, GNSS segments", "exec"), namespace)  # noqa: S102
    assert namespace["result"].counts["scans"] == 0  # the example leaves the scans to the reader
    assert np.isfinite(namespace["fixes"].enu(namespace["rows"].datum)[0]).all()


def test_the_io_api_example_runs_as_written(tmp_path, monkeypatch) -> None:
    (block,) = readme_blocks("## Python API")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    code = compile(block.replace("max_scans=200", "max_scans=20"), "README: Python API, I/O", "exec")
    exec(code, namespace)  # noqa: S102
    assert len(namespace["stamps"]) == len(namespace["poses"]) == 20
    assert (tmp_path / "out" / "tunnel").is_dir()
