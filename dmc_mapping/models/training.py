"""``dmc-mapping train-scene``: train the scene projection head with triplet loss (paper Section III-C).

The backbone stays frozen, so its pooled features are computed once per image and cached; the head
then trains on those features in seconds to minutes on a CPU. Triplets: anchor and positive from
one class, negative from another (random, or semi-hard: farther than the positive but within the
margin, mined once per epoch on the current embedding). A stratified held-out split is classified
each epoch with the paper's mean-distance rule (training images are the references), and the head
of the best held-out epoch is saved (the last epoch when there is no held-out split).

``--fine-tune`` trains the backbone too (end to end on the images, BatchNorm frozen): that needs a
GPU, so the command refuses it on a CPU. The fine-tuned network is saved as a plain torchvision
checkpoint beside the head and is loaded back as ``torchvision:<arch>`` with ``checkpoint_path``.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from dmc_mapping.core.scene_retrieval import ReferenceClasses, SceneClassesError, SceneClassifier, read_class_folders
from dmc_mapping.models.backbone_spec import DEFAULT_BACKBONE, TORCHVISION_PREFIX, CheckpointError
from dmc_mapping.models.backbones import build_backbone
from dmc_mapping.models.engine import get_engine
from dmc_mapping.models.heads import HeadInfo, ProjectionHead, save_head
from dmc_mapping.models.model_options import ModelOption, ModelSettings, add_model_arguments
from dmc_mapping.models.torch_thread import on_torch_thread

MINING = ("random", "semihard")


@dataclass(frozen=True)
class TrainingConfig:
    epochs: int = 20
    batch_size: int = 8  # triplets per step, as in the paper
    margin: float = 0.2
    mining: str = "random"
    val_fraction: float = 0.2
    seed: int = 0
    learning_rate: float = 1e-3
    out_dim: int = 256
    hidden_dim: int = 512

    def validate(self) -> None:
        if self.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not (math.isfinite(self.margin) and self.margin > 0):
            raise ValueError(f"margin must be > 0, got {self.margin}")
        if self.mining not in MINING:
            raise ValueError(f"mining must be one of {MINING}, got {self.mining!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")


@dataclass(frozen=True)
class EpochStats:
    epoch: int
    loss: float  # mean triplet loss over the epoch's steps
    val_accuracy: float | None  # held-out accuracy (mean-distance rule); None without a split


@dataclass
class TrainingResult:
    head: object  # ProjectionHead (typed loosely so this module imports torch lazily)
    classes: tuple[str, ...]
    baseline_accuracy: float | None  # held-out accuracy of the L2-normalised backbone features, no head
    history: list[EpochStats] = field(default_factory=list)
    best_epoch: int = 0

    @property
    def best_accuracy(self) -> float | None:
        return next((s.val_accuracy for s in self.history if s.epoch == self.best_epoch), None)


def stratified_split(labels: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) indices; each class keeps at least one training image."""
    rng = np.random.default_rng(seed)
    train, val = [], []
    for c in np.unique(labels):
        members = rng.permutation(np.flatnonzero(labels == c))
        n_val = min(round(len(members) * val_fraction), len(members) - 1)
        val.extend(members[:n_val].tolist())
        train.extend(members[n_val:].tolist())
    return np.sort(np.array(train, dtype=np.int64)), np.sort(np.array(val, dtype=np.int64))


def mean_distance_accuracy(
    train_emb: np.ndarray, train_labels: np.ndarray, val_emb: np.ndarray, val_labels: np.ndarray
) -> float:
    """Held-out accuracy of the paper's rule: training embeddings are the class references."""
    references = ReferenceClasses({str(c): train_emb[train_labels == c] for c in np.unique(train_labels)})
    predicted = [int(r.label) for r in SceneClassifier(references).classify_batch(val_emb)]
    return float(np.mean(np.array(predicted) == val_labels))


def _l2(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def _triplets(
    anchors: np.ndarray,
    labels: np.ndarray,
    rng: np.random.Generator,
    mining: str,
    margin: float,
    embeddings: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positive and negative indices (into the training set) for each anchor."""
    positives, negatives = np.empty_like(anchors), np.empty_like(anchors)
    distances = None
    if mining == "semihard" and embeddings is not None:
        e = embeddings
        distances = np.sqrt(np.maximum((e * e).sum(1)[:, None] + (e * e).sum(1)[None, :] - 2 * e @ e.T, 0))
    for i, a in enumerate(anchors):
        same = np.flatnonzero(labels == labels[a])
        same = same[same != a]
        other = np.flatnonzero(labels != labels[a])
        p = rng.choice(same)
        n = rng.choice(other)
        if distances is not None:
            d_ap, d_an = distances[a, p], distances[a, other]
            semihard = other[(d_an > d_ap) & (d_an < d_ap + margin)]
            if semihard.size:
                n = rng.choice(semihard)
        positives[i], negatives[i] = p, n
    return positives, negatives


@on_torch_thread
def train_head(
    features: np.ndarray,
    labels: np.ndarray,
    classes: Sequence[str],
    config: TrainingConfig = TrainingConfig(),
    on_epoch: Callable[[EpochStats], None] | None = None,
    progress: bool = True,
) -> TrainingResult:
    """Train a ProjectionHead on cached features [N, D] with integer labels into ``classes``."""
    config.validate()
    features = np.asarray(features, dtype=np.float32)
    labels = np.asarray(labels, dtype=np.int64)
    if features.ndim != 2 or features.shape[0] != labels.shape[0]:
        raise ValueError(f"features {features.shape} and labels {labels.shape} do not match")
    if not np.isfinite(features).all():
        raise ValueError("features contain NaN or inf")
    if len(np.unique(labels)) < 2:
        raise ValueError("triplet training needs at least two classes")
    train_idx, val_idx = stratified_split(labels, config.val_fraction, config.seed)
    x_train, y_train = features[train_idx], labels[train_idx]
    x_val, y_val = features[val_idx], labels[val_idx]
    counts = np.bincount(y_train, minlength=len(classes))
    anchor_pool = np.flatnonzero(counts[y_train] >= 2)
    if anchor_pool.size == 0:
        raise ValueError("triplet training needs a class with at least two training images")

    rng = np.random.default_rng(config.seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        head = ProjectionHead(features.shape[1], config.out_dim, config.hidden_dim)
    optimizer = torch.optim.Adam(head.parameters(), lr=config.learning_rate)
    loss_fn = torch.nn.TripletMarginLoss(margin=config.margin, p=2)
    x_train_t = torch.from_numpy(x_train)

    def embed(x: np.ndarray) -> np.ndarray:
        head.eval()
        with torch.no_grad():
            return head(torch.from_numpy(x)).numpy()

    has_val = len(val_idx) > 0
    baseline = mean_distance_accuracy(_l2(x_train), y_train, _l2(x_val), y_val) if has_val else None
    result = TrainingResult(head=head, classes=tuple(classes), baseline_accuracy=baseline)
    best_state, best_accuracy = None, -1.0
    steps_per_epoch = math.ceil(anchor_pool.size / config.batch_size)
    bar = tqdm(total=config.epochs * steps_per_epoch, desc="triplet training", unit="step", disable=not progress)
    for epoch in range(1, config.epochs + 1):
        mined = embed(x_train) if config.mining == "semihard" else None
        order = rng.permutation(anchor_pool)
        losses = []
        head.train()
        for start in range(0, order.size, config.batch_size):
            anchors = order[start : start + config.batch_size]
            positives, negatives = _triplets(anchors, y_train, rng, config.mining, config.margin, mined)
            loss = loss_fn(head(x_train_t[anchors]), head(x_train_t[positives]), head(x_train_t[negatives]))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()))
            bar.update(1)
        accuracy = mean_distance_accuracy(embed(x_train), y_train, embed(x_val), y_val) if has_val else None
        stats = EpochStats(epoch, float(np.mean(losses)), accuracy)
        result.history.append(stats)
        if on_epoch is not None:
            on_epoch(stats)
        score = accuracy if accuracy is not None else float(epoch)  # no split: keep the last epoch
        if score > best_accuracy:
            best_accuracy = score
            best_state = {k: v.detach().clone() for k, v in head.state_dict().items()}
            result.best_epoch = epoch
    bar.close()
    assert best_state is not None
    head.load_state_dict(best_state)
    head.eval()
    return result


@dataclass
class FineTuneResult(TrainingResult):
    backbone_state: dict = field(default_factory=dict)  # the fine-tuned network's state_dict (CPU tensors)


@on_torch_thread
def fine_tune(
    engine: object,
    images: Sequence[np.ndarray],
    labels: np.ndarray,
    classes: Sequence[str],
    config: TrainingConfig = TrainingConfig(),
    backbone_lr: float = 1e-5,
    on_epoch: Callable[[EpochStats], None] | None = None,
    progress: bool = True,
) -> FineTuneResult:
    """Train the backbone and a head end to end with triplet loss (practical on a GPU only).

    A fresh copy of the engine's backbone is trained (the shared engine is left untouched), with
    BatchNorm statistics frozen (batches of 8 triplets are too small to estimate them) and a
    smaller learning rate than the head's. Same triplets, split and best-epoch rule as
    :func:`train_head`; the images are preprocessed once, as the engine does.
    """
    config.validate()
    if not (math.isfinite(backbone_lr) and backbone_lr > 0):
        raise ValueError(f"backbone_lr must be > 0, got {backbone_lr}")
    labels = np.asarray(labels, dtype=np.int64)
    if len(images) != labels.size:
        raise ValueError(f"{len(images)} images but {labels.size} labels")
    if len(np.unique(labels)) < 2:
        raise ValueError("triplet training needs at least two classes")
    train_idx, val_idx = stratified_split(labels, config.val_fraction, config.seed)
    y_train, y_val = labels[train_idx], labels[val_idx]
    counts = np.bincount(y_train, minlength=len(classes))
    anchor_pool = np.flatnonzero(counts[y_train] >= 2)
    if anchor_pool.size == 0:
        raise ValueError("triplet training needs a class with at least two training images")

    device = engine.device  # type: ignore[attr-defined]
    inputs = engine.preprocess(list(images))  # type: ignore[attr-defined]
    backbone = build_backbone(engine.spec).to(device).eval().requires_grad_(True)  # type: ignore[attr-defined]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        head = ProjectionHead(backbone.feature_dim, config.out_dim, config.hidden_dim).to(device)
    optimizer = torch.optim.Adam(
        [{"params": backbone.parameters(), "lr": backbone_lr}, {"params": head.parameters(), "lr": config.learning_rate}]
    )
    loss_fn = torch.nn.TripletMarginLoss(margin=config.margin, p=2)
    rng = np.random.default_rng(config.seed)

    def forward(rows: np.ndarray) -> torch.Tensor:
        return head(backbone(inputs[rows].to(device)).pooled)

    def embed_all(normalised_features: bool = False) -> np.ndarray:
        head.eval()
        chunks = []
        with torch.no_grad():
            for start in range(0, inputs.shape[0], config.batch_size):
                rows = np.arange(start, min(start + config.batch_size, inputs.shape[0]))
                pooled = backbone(inputs[rows].to(device)).pooled
                out = torch.nn.functional.normalize(pooled, dim=1) if normalised_features else head(pooled)
                chunks.append(out.float().cpu().numpy())
        return np.concatenate(chunks)

    has_val = len(val_idx) > 0
    baseline = None
    if has_val:
        plain = embed_all(normalised_features=True)
        baseline = mean_distance_accuracy(plain[train_idx], y_train, plain[val_idx], y_val)
    result = FineTuneResult(head=head, classes=tuple(classes), baseline_accuracy=baseline)
    best_score = -1.0
    steps = math.ceil(anchor_pool.size / config.batch_size)
    bar = tqdm(total=config.epochs * steps, desc="fine-tuning", unit="step", disable=not progress)
    for epoch in range(1, config.epochs + 1):
        mined = embed_all()[train_idx] if config.mining == "semihard" else None
        order = rng.permutation(anchor_pool)
        losses = []
        head.train()
        for start in range(0, order.size, config.batch_size):
            anchors = order[start : start + config.batch_size]
            positives, negatives = _triplets(anchors, y_train, rng, config.mining, config.margin, mined)
            rows = train_idx[np.concatenate([anchors, positives, negatives])]
            a, p, n = forward(rows).split(anchors.size)
            loss = loss_fn(a, p, n)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()))
            bar.update(1)
        accuracy = None
        if has_val:
            embedded = embed_all()
            accuracy = mean_distance_accuracy(embedded[train_idx], y_train, embedded[val_idx], y_val)
        stats = EpochStats(epoch, float(np.mean(losses)), accuracy)
        result.history.append(stats)
        if on_epoch is not None:
            on_epoch(stats)
        score = accuracy if accuracy is not None else float(epoch)
        if score > best_score:
            best_score = score
            result.best_epoch = epoch
            result.backbone_state = {k: v.detach().cpu().clone() for k, v in backbone.network.state_dict().items()}
            best_head = {k: v.detach().cpu().clone() for k, v in head.state_dict().items()}
    bar.close()
    head = head.cpu()
    head.load_state_dict(best_head)
    result.head = head.eval()
    return result


@on_torch_thread
def extract_features(
    engine: object, data_dir: str | pathlib.Path, batch_size: int = 8, progress: bool = True
) -> tuple[np.ndarray, np.ndarray, tuple[str, ...], list]:
    """Pooled backbone features of every image under ``data_dir/<class>/``, computed once.

    Returns (features [N, D] float32, labels [N], classes, skipped files).
    """
    folders = read_class_folders(data_dir)
    classes = tuple(folders.images)
    images = [im for c in classes for im in folders.images[c]]
    labels = np.array([i for i, c in enumerate(classes) for _ in folders.images[c]], dtype=np.int64)
    chunks = []
    for start in tqdm(range(0, len(images), batch_size), desc="backbone features", unit="batch", disable=not progress):
        chunks.append(engine.pooled_features(images[start : start + batch_size], batch_size))  # type: ignore[attr-defined]
    return np.concatenate(chunks), labels, classes, folders.skipped


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=pathlib.Path, help="folder with one sub-folder of images per class")
    parser.add_argument("--out", required=True, type=pathlib.Path, help="where to write the trained head (.pt)")
    add_model_arguments(parser, ModelOption.TRUNK)  # training runs torch: no --inference-backend
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=8, help="triplets per step (the paper: 8)")
    parser.add_argument("--margin", type=float, default=0.2, help="triplet margin (the paper: 0.2)")
    parser.add_argument("--mining", choices=MINING, default="random")
    parser.add_argument("--val-fraction", type=float, default=0.2, help="held-out share per class (0: none)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate of the head")
    parser.add_argument("--out-dim", type=int, default=256, help="embedding size")
    parser.add_argument("--hidden-dim", type=int, default=512)
    parser.add_argument(
        "--fine-tune",
        action="store_true",
        help="also train the backbone (GPU only); writes OUT's backbone weights beside it as <out>.backbone.pt",
    )
    parser.add_argument("--backbone-lr", type=float, default=1e-5, help="Adam learning rate of the backbone (--fine-tune)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def _fine_tuned_backbone_name(spec_name: str) -> str:
    """The registry name a fine-tuned network is loaded back with (a plain torchvision checkpoint)."""
    return f"{TORCHVISION_PREFIX}resnet152" if spec_name == DEFAULT_BACKBONE else spec_name


def run(args: argparse.Namespace) -> int:
    model = ModelSettings.from_args(args)
    config = TrainingConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        margin=args.margin,
        mining=args.mining,
        val_fraction=args.val_fraction,
        seed=args.seed,
        learning_rate=args.lr,
        out_dim=args.out_dim,
        hidden_dim=args.hidden_dim,
    )
    try:
        config.validate()
        spec = model.backbone_spec
        engine = get_engine(spec, model.preprocessing, model.device, model.threads)
        if args.fine_tune:
            if engine.device.type != "cuda":
                raise ValueError(
                    "--fine-tune trains all of the backbone and needs a GPU (--device cuda on a machine with one); "
                    "on a CPU, train the head alone on cached features (leave out --fine-tune)"
                )
            if not _fine_tuned_backbone_name(spec.name).startswith(TORCHVISION_PREFIX):
                raise ValueError(f"--fine-tune needs a torchvision backbone, not {spec.name!r}")
            folders = read_class_folders(args.data)
            classes = tuple(folders.images)
            images = [im for c in classes for im in folders.images[c]]
            labels = np.array([i for i, c in enumerate(classes) for _ in folders.images[c]], dtype=np.int64)
            skipped = folders.skipped
            feature_dim = engine.feature_dim
        else:
            features, labels, classes, skipped = extract_features(engine, args.data, progress=not args.quiet)
            feature_dim = features.shape[1]
    except (ValueError, RuntimeError, SceneClassesError, CheckpointError) as exc:
        print(f"train-scene: {exc}", file=sys.stderr)
        return 2
    for s in skipped:
        print(f"skipped {s.path} ({s.reason})", file=sys.stderr)
    counts = ", ".join(f"{c}: {int((labels == i).sum())}" for i, c in enumerate(classes))
    print(f"{len(labels)} images in {len(classes)} classes ({counts}); features {feature_dim}-d from {spec.describe()}")

    def report(stats: EpochStats) -> None:
        acc = "" if stats.val_accuracy is None else f", held-out accuracy {stats.val_accuracy:.3f}"
        print(f"epoch {stats.epoch}/{config.epochs}: triplet loss {stats.loss:.4f}{acc}", flush=True)

    try:
        if args.fine_tune:
            result: TrainingResult = fine_tune(
                engine, images, labels, classes, config, args.backbone_lr, on_epoch=report, progress=not args.quiet
            )
        else:
            result = train_head(features, labels, classes, config, on_epoch=report, progress=not args.quiet)
    except ValueError as exc:
        print(f"train-scene: {exc}", file=sys.stderr)
        return 2
    if result.baseline_accuracy is not None:
        print(
            f"held-out accuracy: {result.best_accuracy:.3f} with the head (epoch {result.best_epoch}), "
            f"{result.baseline_accuracy:.3f} without"
        )
    training: dict[str, float | int | str] = {
        "margin": config.margin,
        "epochs": config.epochs,
        "best_epoch": result.best_epoch,
        "batch_size": config.batch_size,
        "mining": config.mining,
        "seed": config.seed,
        "images": len(labels),
        "fine_tuned": int(args.fine_tune),
    }
    if result.best_accuracy is not None:
        training["val_accuracy"] = result.best_accuracy
        training["baseline_val_accuracy"] = float(result.baseline_accuracy or 0.0)
    backbone_name = spec.name
    if isinstance(result, FineTuneResult):
        backbone_path = args.out.with_name(args.out.stem + ".backbone.pt")
        backbone_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = backbone_path.with_name(backbone_path.name + ".tmp")
        torch.save(result.backbone_state, tmp)
        tmp.replace(backbone_path)
        backbone_name = _fine_tuned_backbone_name(spec.name)
        training["backbone_checkpoint"] = str(backbone_path)
        print(f"saved the fine-tuned backbone to {backbone_path}: use backbone {backbone_name} with this checkpoint")
    info = HeadInfo(
        backbone=backbone_name,
        classes=classes,
        in_dim=feature_dim,
        out_dim=config.out_dim,
        hidden_dim=config.hidden_dim,
        preprocessing=model.preprocessing,
        training=training,
    )
    save_head(args.out, result.head, info)  # type: ignore[arg-type]
    print(f"saved head to {args.out}")
    return 0
