"""The grasp evaluator: from the object's points (and the person's hand points) in the hand
frame, the probability that closing the gripper now ends in a handover (the role of the
6-DoF GraspNet evaluator in GA-DDPG's handover system, Wang et al., CoRL 2021, Sec. 4.3).

A small PointNet (shared per-point MLP, max pooling, MLP head; 19k parameters, under 0.1 MB): the
question is local (what lies between and around the fingers), so one global feature of the
hand-frame points is enough; the GA-DDPG PointNet++ trunk would cost far more per score. Inputs are
``policy.features.policy_input`` rows, the same function the learned policy uses; the label
channel marks hand points.

Inference (``GraspScorer``) imports no simulator; training (``train_grasp_score``) reads the
datasets ``policy.training.grasp_data`` writes.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from policy.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from policy.features import FeatureConfig, policy_input

CHECKPOINT_SCHEMA = "handover.grasp_score/1"
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "grasp_score" / "grasp_score.pt"


@dataclasses.dataclass(frozen=True)
class ScoreNetConfig:
    point_widths: tuple[int, ...] = (32, 64, 128)
    head_widths: tuple[int, ...] = (64,)
    point_scale: float = 10.0  # metres -> decimetres: hand-frame coordinates near unit size


class GraspScoreNet(nn.Module):
    """``(B, N, 3)`` hand-frame points and ``(B, N)`` labels (0 object, 1 hand) -> ``(B,)`` logits."""

    def __init__(self, config: ScoreNetConfig = ScoreNetConfig()):
        super().__init__()
        self.config = config
        layers, width = [], 4
        for w in config.point_widths:
            layers += [nn.Linear(width, w), nn.ReLU()]
            width = w
        self.point_mlp = nn.Sequential(*layers)
        head = []
        for w in config.head_widths:
            head += [nn.Linear(width, w), nn.ReLU()]
            width = w
        self.head = nn.Sequential(*head, nn.Linear(width, 1))

    def forward(self, points: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        if points.ndim != 3 or points.shape[-1] != 3 or labels.shape != points.shape[:2]:
            raise ValueError(f"GraspScoreNet: points (B, N, 3) and labels (B, N), got {tuple(points.shape)} "
                             f"and {tuple(labels.shape)}")
        x = torch.cat([points * self.config.point_scale, labels.unsqueeze(-1).to(points.dtype)], dim=-1)
        return self.head(self.point_mlp(x).amax(dim=1)).squeeze(-1)


@dataclasses.dataclass(frozen=True)
class TrainScoreConfig:
    network: ScoreNetConfig = ScoreNetConfig()
    epochs: int = 30
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    jitter_m: float = 0.002  # per-point noise during training
    threshold_beta: float = 0.5  # the threshold maximises F-beta on validation (< 1: precision first)
    seed: int = 0


def _tensors(data: dict[str, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return (torch.as_tensor(data["points"], dtype=torch.float32), torch.as_tensor(data["point_labels"].astype(np.float32)),
            torch.as_tensor(data["label"].astype(np.float32)))


def _augment(points: torch.Tensor, generator: torch.Generator, jitter_m: float) -> torch.Tensor:
    """Half the batch turned 180 degrees about the approach axis (the gripper's own symmetry:
    the same grasp, fingers swapped), plus point jitter."""
    flip = torch.rand(points.shape[0], generator=generator) < 0.5
    sign = torch.ones(points.shape[0], 1, 3)
    sign[flip, :, :2] = -1.0
    return points * sign + jitter_m * torch.randn(points.shape, generator=generator)


def bce_loss(net: GraspScoreNet, points, labels, targets, pos_weight: float | None = None) -> torch.Tensor:
    weight = None if pos_weight is None else torch.tensor(pos_weight)
    return nn.functional.binary_cross_entropy_with_logits(net(points, labels), targets, pos_weight=weight)


@torch.no_grad()
def predict(net: GraspScoreNet, points: torch.Tensor, labels: torch.Tensor, batch: int = 256) -> np.ndarray:
    net.eval()
    out = [torch.sigmoid(net(points[i:i + batch], labels[i:i + batch])) for i in range(0, len(points), batch)]
    return torch.cat(out).numpy() if out else np.zeros(0)


def roc_auc(scores: np.ndarray, targets: np.ndarray) -> float | None:
    """Area under the ROC curve (the Mann-Whitney statistic, ties counted half); None
    without both classes."""
    pos, neg = scores[targets == 1], scores[targets == 0]
    if len(pos) == 0 or len(neg) == 0:
        return None
    greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(greater / (len(pos) * len(neg)))


def roc_curve(scores: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(false positive rates, true positive rates) over every threshold, from (0, 0)."""
    order = np.argsort(-scores, kind="stable")
    t = targets[order]
    tpr = np.concatenate([[0.0], np.cumsum(t) / max(t.sum(), 1)])
    fpr = np.concatenate([[0.0], np.cumsum(1 - t) / max((1 - t).sum(), 1)])
    return fpr, tpr


def precision_recall(scores: np.ndarray, targets: np.ndarray, threshold: float) -> tuple[float | None, float | None]:
    predicted = scores >= threshold
    tp = int((predicted & (targets == 1)).sum())
    precision = tp / predicted.sum() if predicted.sum() else None
    recall = tp / (targets == 1).sum() if (targets == 1).sum() else None
    return (None if precision is None else float(precision)), (None if recall is None else float(recall))


def choose_threshold(scores: np.ndarray, targets: np.ndarray, beta: float) -> float:
    """The score threshold maximising F-beta (ties: the higher threshold)."""
    best, best_f = 0.5, -1.0
    for threshold in np.unique(np.round(scores, 4)):
        p, r = precision_recall(scores, targets, threshold)
        if p is None or r is None or p + r == 0:
            continue
        f = (1 + beta**2) * p * r / (beta**2 * p + r)
        if f >= best_f:
            best, best_f = float(threshold), f
    return best


def bootstrap_auc_ci(scores: np.ndarray, targets: np.ndarray, resamples: int = 1000, seed: int = 0) -> list[float] | None:
    """95% percentile-bootstrap interval of the ROC AUC (small held-out sets: say how sure)."""
    rng = np.random.default_rng(seed)
    aucs = []
    for _ in range(resamples):
        i = rng.integers(len(scores), size=len(scores))
        auc = roc_auc(scores[i], targets[i])
        if auc is not None:
            aucs.append(auc)
    return [float(np.percentile(aucs, 2.5)), float(np.percentile(aucs, 97.5))] if aucs else None


def ranking_metrics(scores: np.ndarray, targets: np.ndarray) -> dict:
    """What holds at every threshold: the counts and the ROC AUC with its bootstrap interval."""
    return {"n": int(len(targets)), "positives": int(targets.sum()), "roc_auc": roc_auc(scores, targets),
            "roc_auc_ci95": bootstrap_auc_ci(scores, targets)}


def split_metrics(scores: np.ndarray, targets: np.ndarray, threshold: float) -> dict:
    precision, recall = precision_recall(scores, targets, threshold)
    return {**ranking_metrics(scores, targets), "precision": precision, "recall": recall, "threshold": threshold}


def operating_points(scores: np.ndarray, targets: np.ndarray, thresholds: list[float]) -> list[dict]:
    """Precision and recall at each threshold, with how many poses it would close on."""
    rows = []
    for t in thresholds:
        precision, recall = precision_recall(scores, targets, t)
        rows.append({"threshold": t, "precision": precision, "recall": recall, "closes": int((scores >= t).sum())})
    return rows


def evaluate(net: GraspScoreNet, datasets: dict[str, dict], thresholds: list[float]) -> dict:
    """A trained evaluator on held-out datasets: per split, its ROC AUC (with the bootstrap
    interval) and precision and recall at each operating point."""
    report = {}
    for split, data in datasets.items():
        scores, targets = predict(net, *_tensors(data)[:2]), data["label"].astype(int)
        report[split] = {**ranking_metrics(scores, targets),
                         "operating_points": operating_points(scores, targets, thresholds)}
    return report


def train_network(train: dict, val: dict, config: TrainScoreConfig, progress=None) -> tuple[GraspScoreNet, list[dict]]:
    """BCE with the positives weighted up to balance the classes; keeps the epoch with the
    best validation AUC. Returns the network and one row per epoch."""
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    net = GraspScoreNet(config.network)
    optimiser = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    points, labels, targets = _tensors(train)
    val_points, val_labels, val_targets = _tensors(val)
    positives = float(targets.sum())
    pos_weight = (len(targets) - positives) / positives if positives else None
    rows, best, best_state = [], -1.0, None
    for epoch in range(config.epochs):
        net.train()
        order = torch.randperm(len(points), generator=generator)
        total, start = 0.0, time.perf_counter()
        for i in range(0, len(order), config.batch_size):
            idx = order[i:i + config.batch_size]
            loss = bce_loss(net, _augment(points[idx], generator, config.jitter_m), labels[idx], targets[idx], pos_weight)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(idx)
        val_scores = predict(net, val_points, val_labels)
        auc = roc_auc(val_scores, val_targets.numpy())
        rows.append({"epoch": epoch, "train_loss": total / max(len(order), 1), "val_auc": auc,
                     "epoch_s": time.perf_counter() - start})
        if progress is not None:
            progress(rows[-1])
        if auc is not None and auc > best:
            best, best_state = auc, {k: v.clone() for k, v in net.state_dict().items()}
    if best_state is not None:
        net.load_state_dict(best_state)
    return net.eval(), rows


def _plot_roc(curves: dict[str, tuple[np.ndarray, np.ndarray, float | None]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    for name, (fpr, tpr, auc) in curves.items():
        ax.plot(fpr, tpr, label=f"{name} (AUC {auc:.3f})" if auc is not None else name)
    ax.plot([0, 1], [0, 1], color="grey", linewidth=0.8, linestyle="--")
    ax.set(xlabel="false positive rate", ylabel="true positive rate", title="grasp score ROC (held-out objects)")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fit_and_report(datasets: dict[str, dict], out: Path, config: TrainScoreConfig, features: FeatureConfig,
                   meta: dict, progress=None) -> dict:
    """Train on ``train``, keep the best epoch and pick the threshold on ``val``, report on
    ``test``; writes grasp_score.pt, metrics.json and roc.png into ``out``."""
    net, rows = train_network(datasets["train"], datasets["val"], config, progress)
    scores = {s: predict(net, *_tensors(d)[:2]) for s, d in datasets.items()}
    targets = {s: d["label"].astype(int) for s, d in datasets.items()}
    threshold = choose_threshold(scores["val"], targets["val"], config.threshold_beta)
    metrics = {s: split_metrics(scores[s], targets[s], threshold) for s in datasets}
    for s in ("val", "test"):  # per kind of pose, to see what the score separates
        for kind in np.unique(datasets[s]["kind"]):
            m = datasets[s]["kind"] == kind
            metrics[f"{s}_{kind}"] = split_metrics(scores[s][m], targets[s][m], threshold)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"schema": CHECKPOINT_SCHEMA, "threshold": threshold, "metrics": metrics, "epochs": rows,
           "parameters": sum(p.numel() for p in net.parameters()), **meta}
    save_checkpoint(out / "grasp_score.pt", {"net": net},
                    config={"schema": CHECKPOINT_SCHEMA, "network": dataclasses.asdict(config.network),
                            "features": dataclasses.asdict(features)},
                    meta={"threshold": threshold, "metrics": metrics, **meta})
    (out / "metrics.json").write_text(json.dumps(doc, indent=1))
    _plot_roc({s: (*roc_curve(scores[s], targets[s]), metrics[s]["roc_auc"]) for s in ("val", "test")}, out / "roc.png")
    return doc


class GraspScorer:
    """The shipped evaluator at inference: world-frame track points and the hand pose in,
    the probability of a successful handover when closing now out."""

    def __init__(self, net: GraspScoreNet, features: FeatureConfig, threshold: float, seed: int = 0):
        self.net, self.features, self.threshold = net.eval(), features, threshold
        self.rng = np.random.default_rng(seed)

    @classmethod
    def from_checkpoint(cls, path: Path | str = DEFAULT_CHECKPOINT) -> "GraspScorer":
        ckpt = load_checkpoint(path)
        if ckpt.config.get("schema") != CHECKPOINT_SCHEMA:
            raise CheckpointError(f"{path}: schema {ckpt.config.get('schema')!r}, expected {CHECKPOINT_SCHEMA!r}")
        network = ScoreNetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in ckpt.config["network"].items()})
        net = GraspScoreNet(network)
        load_checkpoint(path, {"net": net})
        return cls(net, FeatureConfig(**ckpt.config["features"]), float(ckpt.meta["threshold"]))

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    @torch.no_grad()
    def score(self, object_points_world: np.ndarray, T_world_ee: np.ndarray,
              hand_points_world: np.ndarray | None = None) -> float:
        x = policy_input(object_points_world, T_world_ee, 0, self.features, self.rng, hand_points_world)
        points = torch.as_tensor(x.points[None])
        labels = torch.as_tensor(x.labels[None].astype(np.float32))
        return float(torch.sigmoid(self.net(points, labels))[0])

