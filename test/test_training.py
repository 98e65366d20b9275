"""Triplet training of the scene head, the head file format, and the train-scene command."""

from __future__ import annotations

import argparse
import pathlib
import re

import cv2
import numpy as np
import pytest
import torch

from dmc_mapping.models.backbones import DEFAULT_BACKBONE, CheckpointError
from dmc_mapping.models.heads import HeadInfo, ProjectionHead, SceneEmbedder, load_head, save_head
from dmc_mapping.models.training import (
    TrainingConfig,
    add_arguments,
    mean_distance_accuracy,
    run,
    stratified_split,
    train_head,
)


def _nuisance_dominated_features(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """4 classes whose differences are small next to 3 shared nuisance directions (lighting-like).

    Raw Euclidean distances are dominated by the nuisance, so the untrained embedding is poor;
    a head that learns to project the nuisance out separates the classes.
    """
    rng = np.random.default_rng(seed)
    classes, per_class, dim = 4, 30, 64
    centres = rng.normal(0, 1.0, (classes, dim))
    nuisance = rng.normal(0, 1.0, (3, dim))
    labels = np.repeat(np.arange(classes), per_class)
    features = centres[labels] + rng.normal(0, 3.0, (labels.size, 3)) @ nuisance + rng.normal(0, 0.3, (labels.size, dim))
    return features.astype(np.float32), labels


@pytest.mark.parametrize("mining", ["random", "semihard"])
def test_trained_head_beats_the_untrained_embedding_on_held_out_data(mining: str) -> None:
    torch.set_num_threads(2)
    features, labels = _nuisance_dominated_features()
    config = TrainingConfig(epochs=8, val_fraction=0.25, mining=mining, out_dim=32, hidden_dim=64)
    seen = []
    result = train_head(features, labels, list("abcd"), config, on_epoch=seen.append, progress=False)
    assert [s.epoch for s in seen] == list(range(1, 9))
    assert result.baseline_accuracy is not None and result.best_accuracy is not None
    assert result.best_accuracy >= 0.85
    assert result.best_accuracy >= result.baseline_accuracy + 0.3
    assert seen[-1].loss < seen[0].loss
    # the returned head is the best epoch's: re-evaluating it reproduces the recorded accuracy
    train_idx, val_idx = stratified_split(labels, 0.25, config.seed)
    with torch.no_grad():
        embedded = result.head(torch.from_numpy(features)).numpy()  # type: ignore[operator]
    again = mean_distance_accuracy(embedded[train_idx], labels[train_idx], embedded[val_idx], labels[val_idx])
    assert again == pytest.approx(result.best_accuracy)


def test_training_is_deterministic_for_a_seed() -> None:
    features, labels = _nuisance_dominated_features()
    config = TrainingConfig(epochs=2, out_dim=8, hidden_dim=16)
    a = train_head(features, labels, list("abcd"), config, progress=False)
    b = train_head(features, labels, list("abcd"), config, progress=False)
    assert [s.loss for s in a.history] == [s.loss for s in b.history]


def test_stratified_split_keeps_a_training_image_per_class() -> None:
    labels = np.array([0, 0, 0, 0, 0, 1, 2, 2])
    train, val = stratified_split(labels, 0.5, seed=1)
    assert set(labels[train]) == {0, 1, 2}
    assert sorted(np.concatenate([train, val]).tolist()) == list(range(8))
    assert (labels[val] == 1).sum() == 0


def test_training_refuses_what_it_cannot_learn_from() -> None:
    features, labels = _nuisance_dominated_features()
    with pytest.raises(ValueError, match="two classes"):
        train_head(features, np.zeros_like(labels), ["a"], TrainingConfig(epochs=1), progress=False)
    with pytest.raises(ValueError, match="at least two training images"):
        train_head(features[:2], np.array([0, 1]), ["a", "b"], TrainingConfig(epochs=1), progress=False)
    bad = features.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        train_head(bad, labels, list("abcd"), TrainingConfig(epochs=1), progress=False)
    for config, field in [
        (TrainingConfig(margin=0.0), "margin"),
        (TrainingConfig(mining="hardest"), "mining"),
        (TrainingConfig(val_fraction=1.0), "val_fraction"),
        (TrainingConfig(batch_size=0), "batch_size"),
    ]:
        with pytest.raises(ValueError, match=field):
            config.validate()


def test_head_output_is_l2_normalised_and_embedder_normalises_without_head() -> None:
    head = ProjectionHead(16, 4, 8)
    out = SceneEmbedder(head)(torch.rand(5, 16))
    assert out.shape == (5, 4) and out.dtype == np.float32
    assert np.allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-6)
    plain = SceneEmbedder()(np.array([3.0, 4.0]))
    assert np.allclose(plain, [[0.6, 0.8]])


def _info(in_dim: int = 16) -> HeadInfo:
    return HeadInfo(backbone="tiny", classes=("a", "b"), in_dim=in_dim, out_dim=4, hidden_dim=8, training={"margin": 0.2})


def test_head_round_trip_keeps_weights_and_metadata(tmp_path: pathlib.Path) -> None:
    head = ProjectionHead(16, 4, 8)
    save_head(tmp_path / "head.pt", head, _info())
    loaded, info = load_head(tmp_path / "head.pt", backbone="tiny", feature_dim=16)
    assert info.classes == ("a", "b") and info.training == {"margin": 0.2} and info.created
    x = torch.rand(3, 16)
    with torch.no_grad():
        assert torch.allclose(loaded(x), head.eval()(x))
    assert not (tmp_path / "head.pt.tmp").exists()


def test_head_that_does_not_fit_is_a_checkpoint_error(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "head.pt"
    save_head(path, ProjectionHead(16, 4, 8), _info())
    with pytest.raises(CheckpointError, match="takes 16-d features, the backbone gives 2048-d"):
        load_head(path, feature_dim=2048)
    with pytest.raises(CheckpointError, match="trained on backbone 'tiny'"):
        load_head(path, backbone=DEFAULT_BACKBONE)
    with pytest.raises(CheckpointError, match="not found"):
        load_head(tmp_path / "absent.pt")
    (tmp_path / "corrupt.pt").write_bytes(b"garbage" * 20)
    with pytest.raises(CheckpointError, match="not a readable head file"):
        load_head(tmp_path / "corrupt.pt")
    torch.save({"fc.weight": torch.zeros(2, 2)}, tmp_path / "state_dict.pt")
    with pytest.raises(CheckpointError, match="not a dmc_mapping scene head"):
        load_head(tmp_path / "state_dict.pt")
    save_head(tmp_path / "lying.pt", ProjectionHead(16, 4, 8), _info(in_dim=32))
    with pytest.raises(CheckpointError, match="do not fit its own metadata"):
        load_head(tmp_path / "lying.pt")


def _image_folder(root: pathlib.Path) -> pathlib.Path:
    rng = np.random.default_rng(0)
    for name, base in {"dark": 20, "bright": 230}.items():
        (root / name).mkdir(parents=True)
        for i in range(5):
            image = np.clip(base + rng.normal(0, 20, (48, 64, 3)), 0, 255).astype(np.uint8)
            cv2.imwrite(str(root / name / f"{i}.png"), image)
    (root / "dark" / "notes.txt").write_text("skipped")
    return root


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(argv)


def test_train_scene_command_end_to_end(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = _image_folder(tmp_path / "data")
    out = tmp_path / "heads" / "head.pt"
    argv = ["--data", str(data), "--out", str(out), "--backbone", "tiny", "--device", "cpu", "--epochs", "2"]
    assert run(_parse([*argv, "--out-dim", "8", "--hidden-dim", "16", "--val-fraction", "0.4", "--quiet"])) == 0
    printed = capsys.readouterr()
    assert "10 images in 2 classes (bright: 5, dark: 5)" in printed.out
    assert re.search(r"epoch 2/2: triplet loss [0-9.]+, held-out accuracy [0-9.]+", printed.out)
    assert "notes.txt (not an image file)" in printed.err
    _, info = load_head(out, backbone="tiny", feature_dim=64)
    assert info.classes == ("bright", "dark") and info.out_dim == 8
    assert info.training["margin"] == pytest.approx(0.2) and info.training["images"] == 10


def test_train_scene_command_reports_bad_input(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(_parse(["--data", str(tmp_path / "absent"), "--out", str(tmp_path / "h.pt"), "--backbone", "tiny"])) == 2
    assert "does not exist" in capsys.readouterr().err
    data = _image_folder(tmp_path / "data")
    assert run(_parse(["--data", str(data), "--out", str(tmp_path / "h.pt"), "--margin", "-1"])) == 2
    assert "margin" in capsys.readouterr().err
    assert not (tmp_path / "h.pt").exists()


def test_fine_tuning_trains_a_copy_of_the_backbone(tmp_path: pathlib.Path) -> None:
    """Device-agnostic code path, run here on the CPU with tiny (the command itself wants a GPU)."""
    from dmc_mapping.core.scene_retrieval import read_class_folders
    from dmc_mapping.models.backbones import BackboneSpec, build_backbone
    from dmc_mapping.models.engine import get_engine
    from dmc_mapping.models.training import fine_tune

    folders = read_class_folders(_image_folder(tmp_path / "data"))
    classes = tuple(folders.images)
    images = [im for c in classes for im in folders.images[c]]
    labels = np.array([i for i, c in enumerate(classes) for _ in folders.images[c]])
    engine = get_engine(BackboneSpec("tiny"), "resmem", "cpu")
    config = TrainingConfig(epochs=2, val_fraction=0.4, out_dim=8, hidden_dim=16, learning_rate=1e-2)
    result = fine_tune(engine, images, labels, classes, config, backbone_lr=1e-2, progress=False)
    assert [s.epoch for s in result.history] == [1, 2] and result.baseline_accuracy is not None
    pristine = build_backbone(BackboneSpec("tiny")).network.state_dict()
    assert any(not torch.equal(result.backbone_state[k], pristine[k]) for k in pristine)
    # the process-wide engine other nodes share is untouched
    assert all(torch.equal(engine.backbone.network.state_dict()[k], pristine[k]) for k in pristine)
    with torch.no_grad():
        out = result.head(torch.rand(3, 64))  # type: ignore[operator]
    assert torch.allclose(out.norm(dim=1), torch.ones(3), atol=1e-5)


def test_fine_tune_command_refuses_a_cpu(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = _image_folder(tmp_path / "data")
    args = _parse(["--data", str(data), "--out", str(tmp_path / "h.pt"), "--backbone", "tiny", "--device", "cpu",
                   "--fine-tune"])  # fmt: skip
    assert run(args) == 2
    assert "--fine-tune trains all of the backbone and needs a GPU" in capsys.readouterr().err
    assert not (tmp_path / "h.pt").exists()
