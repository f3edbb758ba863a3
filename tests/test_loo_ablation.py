"""scripts/loo_ablation.py: the committed Table III experiment stays runnable as committed."""

from __future__ import annotations

import pytest

from pr_model.models import model_class
from pr_model.train.config import CheckpointEntry, CrossValidationConfig, TrainConfig, read_yaml

PAPER_ROWS = {"SPVSoAP3D (stages 1-2)", "SPVSoAP3D +FC", "SPVSoAP3D +FC+LOG", "SPVSoAP3D +FC+LOG+PN",
              "LOGG3D-Net", "PointNetVLAD", "OverlapTransformer", "Scan Context"}
POSITIONAL_ROW = "SPVSoAP3D +FC+LOG+PN, fixed row-frame features (not in the paper)"
DEFAULT_ROW = "SPVSoAP3D LOG+PN, fixed row-frame features, no FC (the default model's config)"


def test_the_config_holds_the_papers_rows_with_one_training_budget(load_script):
    script = load_script("loo_ablation")
    cfg = CrossValidationConfig.parse(read_yaml(script.CONFIG), str(script.CONFIG))
    assert set(cfg.models) == PAPER_ROWS | {POSITIONAL_ROW, DEFAULT_ROW}
    assert len(script.SEQUENCES) >= 4 and len({w for w, _, _ in script.SEQUENCES}) == 3  # all three worlds
    learned = {n: m for n, m in cfg.models.items() if model_class(m.model).trainable}
    assert set(learned) == PAPER_ROWS - {"Scan Context"} | {POSITIONAL_ROW, DEFAULT_ROW}
    assert not any(isinstance(m, CheckpointEntry) for m in cfg.models.values())  # each fold trains its own
    budget = {(m.mode, m.epochs, m.batch_size, m.lr, m.max_tuples_per_epoch, m.seed) for m in learned.values()}
    assert len(budget) == 1  # a fair table: every learned row gets the same training
    stages = {n: (m.model_settings.get("fc", True), m.model_settings.get("log", True), m.model_settings.get("pn", True))
              for n, m in learned.items() if m.model == "spvsoap3d" and n not in (POSITIONAL_ROW, DEFAULT_ROW)}
    assert stages == {"SPVSoAP3D (stages 1-2)": (False, False, False), "SPVSoAP3D +FC": (True, False, False),
                      "SPVSoAP3D +FC+LOG": (True, True, False), "SPVSoAP3D +FC+LOG+PN": (True, True, True)}
    assert learned[POSITIONAL_ROW].model_settings.get("positional") is True
    default = TrainConfig.from_yaml(script.ROOT / "pr_model" / "weights" / "spvsoap3d_default.train.yaml")
    row, keys = learned[DEFAULT_ROW].model_settings, ("positional", "log_eps", "fc")
    assert {k: row.get(k) for k in keys} == {k: default.model_settings.get(k) for k in keys}
    for m in learned.values():
        assert isinstance(m, TrainConfig) and m.build_model().trainable


def test_run_refuses_without_the_data(load_script, tmp_path):
    script = load_script("loo_ablation")
    with pytest.raises(SystemExit, match="loo_ablation.py data"):
        script.main(["run", "--root", str(tmp_path)])
