"""Bad input to pr_model: one clear error naming the file (and scan), exit status 1 from the CLI,
no traceback, and no output written, or none that looks complete."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import pr_model
from pr_model import cli
from pr_model.checkpoint import load_model, save_checkpoint
from pr_model.device import resolve_device
from pr_model.errors import DatasetError, PRModelError
from pr_model.horto import read_sequence, write_sequence
from pr_model.models import build_model
from pr_model.train.config import CrossValidationConfig, TrainConfig

TINY = dict(cr=0.16, num_points=256, d=16, c=8)
N = 6

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_sequence(root: Path, seed: int = 0):
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (N, 1, 1))
    poses[:, 0, 3] = np.arange(N) * 0.5
    scans = [rng.normal(0, 3, (300, 4)).astype(np.float32) for _ in range(N)]
    return write_sequence(root, scans, poses)


@pytest.fixture
def seq(tmp_path):
    return make_sequence(tmp_path / "A")


@pytest.fixture
def run(monkeypatch, capsys):
    """run(*args) -> (exit status, stdout, stderr) of ``pr-model args`` in this process."""

    def run(*args) -> tuple[int, str, str]:
        monkeypatch.setattr(sys, "argv", ["pr-model", *map(str, args)])
        with pytest.raises(SystemExit) as done:
            cli.main()
        out = capsys.readouterr()
        return done.value.code, out.out, out.err

    return run


def failed(result, *names) -> str:
    """The one error line of a failed run (after any progress lines), checked to name ``names``."""
    code, _, err = result
    lines = err.strip().splitlines()
    assert code == 1 and "Traceback" not in err and [x for x in lines if x.startswith("error: ")] == lines[-1:], err
    for name in names:
        assert str(name) in lines[-1], err
    return lines[-1]


def write_yaml(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


# --- configs ----------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["train", "cross-validate"])
def test_a_config_that_is_not_utf8_is_named(run, seq, tmp_path, command):
    cfg = tmp_path / "bin.yaml"
    cfg.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    failed(run(command, seq.root, "-c", cfg, "-o", tmp_path / "out"), f"{cfg}: not a UTF-8 text file")
    assert not (tmp_path / "out").exists()


def test_resuming_from_a_train_config_that_is_no_mapping_names_it(run, seq, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    write_yaml(out / "train_config.yaml", "- 1\n- 2\n")
    failed(run("train", seq.root, "-o", out, "--resume"), out / "train_config.yaml", "got list")


def test_relative_paths_in_a_cross_validation_config_are_read_from_its_folder(tmp_path, monkeypatch):
    """A cv.yaml names its checkpoints and backbones beside it, wherever the command runs from."""
    folder = tmp_path / "configs"
    folder.mkdir()
    stage1 = tmp_path / "runs" / "stage1.pt"
    write_yaml(folder / "cv.yaml", "models:\n  fixed: {checkpoint: w/best.pt}\n"
               "  stage2: {model: scancontext, init_backbone: w/stage1.pt}\n"
               f"  absolute: {{model: scancontext, init_backbone: {stage1}}}\n")
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    models = CrossValidationConfig.from_yaml(Path("../configs/cv.yaml")).models
    assert models["fixed"].checkpoint.resolve() == (folder / "w" / "best.pt").resolve()
    assert models["stage2"].init_backbone.resolve() == (folder / "w" / "stage1.pt").resolve()
    assert models["absolute"].init_backbone == stage1


def test_a_relative_init_backbone_in_a_training_config_is_read_from_its_folder(tmp_path, monkeypatch, run, seq):
    """As in cv.yaml: ``pr-model train --config configs/t.yaml`` finds the backbone beside the
    YAML from any working directory, and keeps it absolute for ``--resume``."""
    import pr_model.train.trainer as trainer

    folder = tmp_path / "configs"
    folder.mkdir()
    write_yaml(folder / "t.yaml", "model: scancontext\ninit_backbone: w/stage1.pt\n")
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    seen = []

    class Done(Exception):
        pass

    def capture(cfg, *args, **kwargs):
        seen.append(cfg)
        raise Done

    monkeypatch.setattr(trainer, "train", capture)
    with pytest.raises(Done):
        run("train", seq, "--out", tmp_path / "run", "--config", "../configs/t.yaml")
    assert seen[0].init_backbone == (folder / "w" / "stage1.pt").resolve()


def test_a_model_setting_of_the_wrong_type_is_named_once():
    with pytest.raises(PRModelError) as e:
        TrainConfig.parse({"model_config": {"cr": "abc"}}, "t.yaml")
    assert "t.yaml" in str(e.value) and "cr" in str(e.value) and str(e.value).count("abc") == 1


@pytest.mark.parametrize("model, setting, value", [
    ("spvsoap3d", "cr", 0.0), ("spvsoap3d", "cr", 0.001), ("spvsoap3d", "c", 0), ("spvsoap3d", "d", 0),
    ("spvsoap3d", "log_eps", -1.0), ("spvsoap3d", "xyz_scale", 0.0), ("spvsoap3d", "num_points", 0),
    ("logg3d", "power", 0.0), ("logg3d", "cr", -1.0),
])
def test_a_model_setting_out_of_range_is_an_error_naming_it(model, setting, value):
    """Not a ZeroDivisionError at build time, nor a NaN or empty descriptor later."""
    with pytest.raises(PRModelError, match=f"{setting}"):
        TrainConfig.parse({"model": model, "model_config": {setting: value}}, "t.yaml")


# --- devices ----------------------------------------------------------------------------------


def test_resolve_device_keeps_valid_settings_and_refuses_the_rest(monkeypatch):
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(PRModelError, match="'foo' is not one of auto, cpu, cuda"):
        resolve_device("foo")
    with pytest.raises(PRModelError, match="is not one of"):
        resolve_device("meta")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(PRModelError, match="CUDA is not available"):
        resolve_device("cuda:0")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device("auto") == resolve_device("cuda") == torch.device("cuda", 0)
    assert resolve_device("cuda", local_rank=1) == resolve_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(PRModelError, match="no GPU 7 \\(this machine has 2\\)"):
        resolve_device("cuda:7")
    with pytest.raises(PRModelError, match="no GPU 2"):
        resolve_device("cuda", local_rank=2)


def test_a_bad_device_is_one_clear_error_wherever_it_enters(run, seq, tmp_path, checkpoint):
    failed(run("evaluate", seq.root, "-m", "scancontext", "--device", "foo", "-o", tmp_path / "e"), "'foo'")
    failed(run("describe", seq.root, "-k", checkpoint, "--device", "cuda:7", "-o", tmp_path / "d.npy"), "'cuda:7'")
    assert not (tmp_path / "e").exists() and not (tmp_path / "d.npy").exists()
    with pytest.raises(PRModelError, match="t.yaml: device: .*'foo'"):
        TrainConfig.parse({"device": "foo"}, "t.yaml")
    with pytest.raises(PRModelError, match="'foo'"):
        load_model(checkpoint, "foo")
    with pytest.raises(PRModelError, match="'cuda:x'"):
        pr_model.load_pretrained("cuda:x")


# --- checkpoints ------------------------------------------------------------------------------


class Stranger:
    """Not a tensor nor a plain type: a checkpoint holding one is refused."""


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A tiny SPVSoAP3D checkpoint's dict."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ck") / "good.pt"
    save_checkpoint(path, build_model("spvsoap3d", **TINY))
    return torch.load(path, weights_only=True)


@pytest.fixture
def checkpoint(good, tmp_path):
    path = tmp_path / "good.pt"
    torch.save(good, path)
    return path


def _without(d, key):
    return {k: v for k, v in d.items() if k != key}


BAD_CHECKPOINTS = {
    "no config": (lambda c: _without(c, "config"), "has no config"),
    "config a string": (lambda c: {**c, "config": "cr=0.16"}, "'config' is a str"),
    "config value of the wrong type": (lambda c: {**c, "config": {**c["config"], "num_points": "abc"}}, "num_points"),
    "unknown config key": (lambda c: {**c, "config": {**c["config"], "bogus": 1}}, "no setting bogus"),
    "unknown model": (lambda c: {**c, "model": "minkloc"}, "unknown model 'minkloc'"),
    "state_dict a list": (lambda c: {**c, "state_dict": [1, 2]}, "'state_dict' is a list"),
    "state_dict of floats": (lambda c: {**c, "state_dict": dict.fromkeys(c["state_dict"], 0.5)}, "is a float, not"),
    "empty state_dict": (lambda c: {**c, "state_dict": {}}, r"\d+ missing: \S+, \S+, \S+, \.\.\.\)$"),
    "extra weights": (lambda c: {**c, "state_dict": {**c["state_dict"], "x.w": torch.zeros(1)}}, "1 unexpected: x.w"),
    "a stranger inside": (lambda c: {**c, "meta": {"who": Stranger()}}, "refused: it holds .*Stranger"),
}


@pytest.mark.parametrize("case", BAD_CHECKPOINTS)
def test_a_malformed_checkpoint_is_a_short_error_naming_it(good, tmp_path, case):
    change, expected = BAD_CHECKPOINTS[case]
    path = tmp_path / "bad.pt"
    torch.save(change(good), path)
    with pytest.raises(DatasetError, match=expected) as e:
        load_model(path)
    message = str(e.value)
    assert message.startswith(f"{path}: ") and len(message) < 300 and "\n" not in message
    assert "weights_only=False" not in message


def test_a_text_file_as_checkpoint_is_named_by_the_cli(run, seq, tmp_path):
    text = write_yaml(tmp_path / "text.pt", "hello\n")
    err = failed(run("describe", seq.root, "-k", text, "-o", tmp_path / "d.npy"), f"{text}: not a loadable checkpoint")
    assert "KeyError" not in err and not (tmp_path / "d.npy").exists()


# --- what is described ------------------------------------------------------------------------


@pytest.fixture
def nan_checkpoint(good, tmp_path):
    path = tmp_path / "nan.pt"
    state = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in good["state_dict"].items()}
    torch.save({**good, "state_dict": state}, path)
    return path


def test_nan_weights_are_refused_by_describe_evaluate_and_cross_validate(run, seq, tmp_path, nan_checkpoint):
    scan = seq.scan_paths[0]
    failed(run("describe", seq.root, "-k", nan_checkpoint, "-o", tmp_path / "d.npy"), scan, "not finite")
    failed(run("evaluate", seq.root, "-k", nan_checkpoint, "--window", "1", "-o", tmp_path / "e"), scan, "not finite")
    other = make_sequence(tmp_path / "B", 1)
    cfg = write_yaml(tmp_path / "cv.yaml", f"models:\n  nan: {{checkpoint: {nan_checkpoint}}}\nwindow: 1\n")
    failed(run("cross-validate", seq.root, other.root, "-c", cfg, "-o", tmp_path / "cv"), scan, "not finite")
    assert not (tmp_path / "d.npy").exists() and not (tmp_path / "e").exists()
    assert not list((tmp_path / "cv").glob("results.*"))


@pytest.mark.parametrize("content", [b"", np.full((10, 4), np.nan, "<f4").tobytes()], ids=["zero-byte", "all-nan"])
def test_a_scan_without_a_finite_point_is_named(run, seq, tmp_path, content):
    seq.scan_paths[2].write_bytes(content)
    failed(run("describe", seq.root, "-m", "scancontext", "-o", tmp_path / "d.npy"), seq.scan_paths[2], "empty cloud")
    assert not (tmp_path / "d.npy").exists()


def test_a_scan_the_model_cannot_describe_is_named(run, seq, tmp_path, good):
    """One stray point 300 km out (a unit error), or no point inside crop_radius: the error names
    the scan's file, not just what went wrong."""
    path = tmp_path / "good.pt"
    torch.save(good, path)
    scan = np.fromfile(seq.scan_paths[3], "<f4").reshape(-1, 4)
    scan[0, 0] = 3e5
    scan.tofile(seq.scan_paths[3])
    failed(run("describe", seq.root, "-k", path, "-o", tmp_path / "d.npy"), seq.scan_paths[3], "300000 m")
    crop = build_model("spvsoap3d", **{**TINY, "crop_radius": 0.01})
    save_checkpoint(tmp_path / "crop.pt", crop)
    failed(run("describe", seq.root, "-k", tmp_path / "crop.pt", "-o", tmp_path / "d.npy"), seq.scan_paths[0],
           "crop_radius")
    assert not (tmp_path / "d.npy").exists()


def test_describing_onto_a_folder_says_it_is_a_folder(run, seq, tmp_path):
    folder = tmp_path / "desc"
    folder.mkdir()
    failed(run("describe", seq.root, "-m", "scancontext", "-o", folder), f"{folder}: is a directory")
    assert not list(tmp_path.glob(".desc*")) and not any(folder.iterdir())


# --- sequences and the protocol ---------------------------------------------------------------


@pytest.mark.parametrize(("file", "line"), [("positions.txt", "nan 0 0"), ("tf_poses.txt", " ".join(["inf"] * 16))])
def test_a_non_finite_position_or_pose_is_named_with_its_line(seq, file, line):
    path = seq.root / file
    lines = path.read_text().splitlines()
    lines[3] = line
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=f"{path}: line 4: not a finite number"):
        read_sequence(seq.root)


@pytest.mark.parametrize(("option", "value"), [("--window", "-5"), ("--r-th", "-1"), ("--r-th", "nan")])
def test_evaluate_refuses_a_negative_window_and_a_threshold_that_is_not_positive(run, seq, tmp_path, option, value):
    failed(run("evaluate", seq.root, "-m", "scancontext", option, value, "-o", tmp_path / "e"),
           option.lstrip("-").replace("-", "_"))
    assert not (tmp_path / "e").exists()
    from pr_model.eval.protocol import evaluate_sequence

    with pytest.raises(ValueError, match="window must be >= 0"):
        evaluate_sequence(build_model("scancontext"), seq, window=-1)


def test_a_failed_sweep_writes_no_figure(run, seq, tmp_path):
    other = make_sequence(tmp_path / "B", 1)
    other.scan_paths[1].write_bytes(b"")
    out = tmp_path / "e"
    failed(run("evaluate", seq.root, other.root, "-m", "scancontext", "--sweep", "--window", "1", "-o", out),
           other.scan_paths[1])
    assert not out.exists()


def test_sweep_figures_of_sequences_with_one_folder_name_are_files_in_out_named_after_them(run, tmp_path):
    """a/horto and b/horto (two simulated sequences) draw range_sweep_a_horto.png and
    range_sweep_b_horto.png in OUT; a third sequence called a_horto would overwrite one, and is refused."""
    a, b = make_sequence(tmp_path / "a" / "horto"), make_sequence(tmp_path / "b" / "horto", 1)
    out = tmp_path / "e"
    code, _, err = run("evaluate", a.root, b.root, "-m", "scancontext", "--sweep", "--window", "1", "-o", out)
    assert code == 0, err
    figures = {"a/horto": out / "range_sweep_a_horto.png", "b/horto": out / "range_sweep_b_horto.png"}
    assert sorted(out.iterdir()) == sorted([out / "evaluation.json", *figures.values()])
    report = json.loads((out / "evaluation.json").read_text())
    assert {name: r["sweep_png"] for name, r in report["sequences"].items()} == {k: str(v) for k, v in figures.items()}
    clash = make_sequence(tmp_path / "a_horto", 2)
    failed(run("evaluate", a.root, b.root, clash.root, "-m", "scancontext", "--sweep", "--window", "1", "-o",
               tmp_path / "e2"), "a/horto and a_horto", "range_sweep_a_horto.png")
    assert not (tmp_path / "e2").exists()


def test_a_sequence_without_queries_is_an_error_naming_it_not_a_nan_recall(run, seq, tmp_path):
    """No scans, or no scan with a true revisit more than --window scans back: no recall to report."""
    from pr_model.eval.protocol import evaluate_sequence

    empty = write_sequence(tmp_path / "empty", [], np.zeros((0, 4, 4)))
    failed(run("evaluate", empty.root, "-m", "scancontext", "-o", tmp_path / "e"), empty.root, "no scans")
    failed(run("evaluate", seq.root, "-m", "scancontext", "-o", tmp_path / "e"), seq.root, "no queries",
           "none of its 6 scans", "window = 100")
    cfg = write_yaml(tmp_path / "cv.yaml", "models:\n  sc: {model: scancontext}\nwindow: 1\n")
    failed(run("cross-validate", seq.root, empty.root, "-c", cfg, "-o", tmp_path / "cv"), empty.root, "no scans")
    assert not (tmp_path / "e").exists() and not (tmp_path / "cv").exists()  # refused before any fold
    with pytest.raises(DatasetError, match="no queries to evaluate"):
        evaluate_sequence(build_model("scancontext"), seq.root)


# --- cross-validation -------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["../../escaped", "a/b", "..", ""])
def test_model_names_that_are_no_folder_names_are_refused(run, seq, tmp_path, name):
    other = make_sequence(tmp_path / "B", 1)
    cfg = write_yaml(tmp_path / "cv.yaml", f"models:\n  '{name}': {{model: scancontext}}\n")
    failed(run("cross-validate", seq.root, other.root, "-c", cfg, "-o", tmp_path / "x" / "cv"), cfg, "cannot name")
    assert not (tmp_path / "x").exists() and not (tmp_path / "escaped").exists()
    from pr_model.eval.cross_validation import cross_validate

    with pytest.raises(PRModelError, match="cannot name a folder"):
        cross_validate({name: TrainConfig(model="scancontext")}, [seq.root, other.root], tmp_path / "x" / "cv")
    assert not (tmp_path / "x").exists()


def test_cross_validation_without_models_is_refused(seq, tmp_path):
    from pr_model.eval.cross_validation import cross_validate

    with pytest.raises(PRModelError, match="cv.yaml: models"):
        CrossValidationConfig.parse({"models": {}}, "cv.yaml")
    with pytest.raises(PRModelError, match="no models"):
        cross_validate({}, [seq.root], tmp_path / "cv")


def test_a_failed_fold_leaves_no_results_table(run, seq, tmp_path):
    other = make_sequence(tmp_path / "B", 1)
    other.scan_paths[1].write_bytes(b"")
    cfg = write_yaml(tmp_path / "cv.yaml", "models:\n  sc: {model: scancontext}\nwindow: 1\n")
    failed(run("cross-validate", seq.root, other.root, "-c", cfg, "-o", tmp_path / "cv"), other.scan_paths[1])
    assert (tmp_path / "cv" / "folds" / "A" / "sc" / "evaluation.json").is_file()  # the fold that ran is kept
    assert not list((tmp_path / "cv").glob("results.*"))


def test_a_training_setting_given_twice_is_an_error_naming_the_file(tmp_path):
    from pr_model.train.config import TrainConfig, TrainConfigError

    path = tmp_path / "twice.yaml"
    path.write_text("model: spvsoap3d\nlr: 0.001\nlr: 0.1\n")
    with pytest.raises(TrainConfigError, match="twice.yaml: not valid YAML.*'lr' is given twice"):
        TrainConfig.from_yaml(path)


def test_merge_keys_still_share_settings_and_a_key_beside_a_merge_overrides_it():
    """The check for keys given twice must not refuse YAML merges (``<<: *anchor``), which
    scripts/loo_ablation.yaml uses to give every row one training budget."""
    from pr_model import strict_yaml

    text = "base: &b {lr: 0.001, epochs: 2}\nrow:\n  <<: *b\n  lr: 0.01\n"
    assert strict_yaml.load(text) == yaml.safe_load(text) == {"base": {"lr": 0.001, "epochs": 2},
                                                              "row": {"lr": 0.01, "epochs": 2}}
    with pytest.raises(yaml.YAMLError, match="'lr' is given twice"):
        strict_yaml.load("row:\n  <<: {epochs: 2}\n  lr: 0.01\n  lr: 0.1\n")


def test_a_nan_training_setting_is_called_not_finite():
    from pr_model.train.config import TrainConfig, TrainConfigError

    with pytest.raises(TrainConfigError, match="lr: Input should be a finite number"):
        TrainConfig.parse({"model": "spvsoap3d", "lr": float("nan")})
