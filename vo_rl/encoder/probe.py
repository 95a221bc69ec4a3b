"""``vo-rl probe``: can a linear read-out of the frozen embeddings tell the appearance regimes apart?

The policy sees a frame only through the frozen encoder's 128-d embedding; if the embedding does
not separate nominal, blur and blur_noise frames, no policy can adapt to them. The probe fits a
linear classifier (scikit-learn: ridge, ``RidgeClassifierCV``, or multinomial logistic regression,
``LogisticRegressionCV``, each after a ``StandardScaler``) from the cached embeddings
(``vo-rl embed``, ``embed/<encoder id>/<regime>``) to the regime label of the stream each came
from, on every frame of every regime of the training split, and reports its accuracy per regime
(the recall of each class, chance = 1/3) on the unseen test split, overall and per rate, with the
confusion matrix. The regularisation strength is chosen by cross-validation on the training split
only, grouped by trajectory key (the same scene at 10/20/40 Hz is one group), so nothing is tuned on
the test split; with fewer than three training trajectories it falls back to ridge's efficient
leave-one-out (logistic: 3-fold) cross-validation.

Outputs in ``--out``: ``probe.json`` (everything) and ``probe.md`` (the table).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vo_data import atomic
from vo_data import store as vstore
from vo_data.config import check_choice
from vo_data.errors import UserError
from vo_data.regimes import Regime

MODELS = ("ridge", "logistic")
#: Regularisation grids searched by cross-validation on the training split.
RIDGE_ALPHAS = tuple(float(a) for a in np.logspace(-2, 4, 13))
LOGISTIC_CS = tuple(float(c) for c in np.logspace(-4, 2, 13))


@dataclass(frozen=True)
class Embeddings:
    """Embeddings of a split: ``x`` (N, D) float32, ``y`` (N,) int (index into ``regimes``),
    ``groups`` (N,) trajectory keys, ``rate_hz`` (N,) float64."""

    x: np.ndarray
    y: np.ndarray
    groups: np.ndarray
    rate_hz: np.ndarray
    regimes: tuple[str, ...]


def load_embeddings(refs: Sequence[Any], encoder_id: str, regimes: Sequence[Regime]) -> Embeddings:
    """Every frame's cached embedding in every regime of ``refs`` (:class:`~vo_rl.streams.splits.TrajRef`).

    Raises:
        UserError: a trajectory without a complete, current cache of ``encoder_id`` for a regime.
    """
    from vo_rl.streams.loader import embed_path, embedding_is_current

    xs, ys, groups, rates = [], [], [], []
    roots: dict[str, Any] = {}
    for ref in refs:
        root = roots.setdefault(ref.store, vstore.open_store(ref.store, mode="r"))
        group = vstore.trajectory_group(root, ref.key)
        for k, regime in enumerate(regimes):
            if not embedding_is_current(group, encoder_id, regime):
                raise UserError(f"{ref.store}::{ref.key}: no current embedding cache "
                                f"{embed_path(encoder_id, regime)}; expected `vo-rl embed {ref.store} "
                                f"--encoder DIR` with the encoder {encoder_id} first")
            e = np.asarray(vstore.read_frames(group[embed_path(encoder_id, regime)]), dtype=np.float32)
            xs.append(e)
            ys.append(np.full(len(e), k, dtype=np.int64))
            groups.append(np.full(len(e), ref.key, dtype=object))
            rates.append(np.full(len(e), float(ref.rate_hz)))
    return Embeddings(x=np.concatenate(xs), y=np.concatenate(ys), groups=np.concatenate(groups),
                      rate_hz=np.concatenate(rates), regimes=tuple(r.value for r in regimes))


def _cv_splits(groups: np.ndarray, y: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]] | None:
    from sklearn.model_selection import GroupKFold

    n = len(set(groups.tolist()))
    if n < 3:
        return None
    return list(GroupKFold(n_splits=min(n, 5)).split(np.zeros(len(y)), y, groups))


def fit_probe(train: Embeddings, model: str = "ridge") -> tuple[Any, float]:
    """(fitted scikit-learn pipeline, chosen regularisation: ridge alpha or logistic C)."""
    from sklearn.linear_model import LogisticRegressionCV, RidgeClassifierCV
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    check_choice("--model", model, MODELS)
    if len(set(train.y.tolist())) < 2:
        raise UserError("probe: the training split holds one regime only; expected at least two")
    cv = _cv_splits(train.groups, train.y)
    if model == "ridge":
        clf = RidgeClassifierCV(alphas=RIDGE_ALPHAS, cv=cv)
    else:
        clf = LogisticRegressionCV(Cs=list(LOGISTIC_CS), cv=cv if cv is not None else 3, max_iter=5000,
                                   scoring="accuracy")
    with warnings.catch_warnings():
        # scikit-learn 1.9 announces changed defaults of arguments not used here; the smallest
        # alphas of the grid can be ill-conditioned on embeddings with dead (constant) channels,
        # which only means cross-validation will not choose them
        warnings.simplefilter("ignore", FutureWarning)
        warnings.filterwarnings("ignore", message="Ill-conditioned matrix")
        warnings.filterwarnings("ignore", message="An ill-conditioned matrix")
        pipe = make_pipeline(StandardScaler(), clf).fit(train.x, train.y)
    reg = float(clf.alpha_) if model == "ridge" else float(np.ravel(clf.C_)[0])
    return pipe, reg


def per_class_accuracy(y_true: np.ndarray, y_pred: np.ndarray, names: Sequence[str]) -> dict[str, float | None]:
    """Fraction of each class's samples predicted as that class (None for a class with none)."""
    out: dict[str, float | None] = {}
    for k, name in enumerate(names):
        m = y_true == k
        out[name] = float(np.mean(y_pred[m] == k)) if m.any() else None
    return out


def confusion(y_true: np.ndarray, y_pred: np.ndarray, n: int) -> list[list[int]]:
    """``[true][predicted]`` counts."""
    c = np.zeros((n, n), dtype=np.int64)
    np.add.at(c, (y_true, y_pred), 1)
    return c.tolist()


def evaluate_probe(pipe: Any, reg: float, train: Embeddings, test: Embeddings, model: str) -> dict[str, Any]:
    """The probe's accuracies on both splits (test: per regime, overall, per rate; confusion)."""
    names = train.regimes
    p_train, p_test = pipe.predict(train.x), pipe.predict(test.x)
    per_rate = {}
    for rate in sorted(set(test.rate_hz.tolist())):
        m = test.rate_hz == rate
        per_rate[f"{rate:g}"] = {"accuracy": float(np.mean(p_test[m] == test.y[m])),
                                 "per_regime": per_class_accuracy(test.y[m], p_test[m], names)}
    return {"model": model, "regularisation": reg,
            "regularisation_name": "alpha" if model == "ridge" else "C",
            "cv": "grouped by trajectory" if _cv_splits(train.groups, train.y) else "ungrouped",
            "regimes": list(names), "chance": 1.0 / len(names),
            "n_train": int(len(train.y)), "n_test": int(len(test.y)),
            "train_trajectories": sorted(set(train.groups.tolist())),
            "test_trajectories": sorted(set(test.groups.tolist())),
            "train_accuracy": float(np.mean(p_train == train.y)),
            "train_per_regime": per_class_accuracy(train.y, p_train, names),
            "test_accuracy": float(np.mean(p_test == test.y)),
            "test_per_regime": per_class_accuracy(test.y, p_test, names),
            "test_per_rate": per_rate,
            "test_confusion": confusion(test.y, p_test, len(names))}


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.1f} %"


def _n(items: Sequence[Any], noun: str) -> str:
    return f"{len(items)} {noun}" if len(items) == 1 else f"{len(items)} {noun[:-1]}ies"


def markdown_text(res: dict[str, Any]) -> str:
    """probe.md: per-regime accuracy on the test split, per rate, and the confusion matrix."""
    names = res["regimes"]
    lines = ["# Linear probe on the frozen embeddings", "",
             f"Encoder `{res['encoder_id']}`. A {res['model']} classifier ({res['regularisation_name']} = "
             f"{res['regularisation']:g}, chosen by cross-validation on the training split, "
             f"{res['cv']}) from each frame's 128-d embedding to the regime of its stream; fit on "
             f"{res['n_train']} training embeddings ({_n(res['train_trajectories'], 'trajectory')}), "
             f"scored on {res['n_test']} embeddings of the unseen test split "
             f"({_n(res['test_trajectories'], 'trajectory')}). Accuracy per regime = share of that "
             f"regime's frames classified as it; chance is {_pct(res['chance'])}.", "",
             "| Split | Rate | All | " + " | ".join(names) + " |",
             "|---|---:|---:|" + "---:|" * len(names)]
    lines.append(f"| train | all | {_pct(res['train_accuracy'])} | "
                 + " | ".join(_pct(res["train_per_regime"][n]) for n in names) + " |")
    lines.append(f"| **test** | all | **{_pct(res['test_accuracy'])}** | "
                 + " | ".join(f"**{_pct(res['test_per_regime'][n])}**" for n in names) + " |")
    for rate, r in res["test_per_rate"].items():
        lines.append(f"| test | {rate} Hz | {_pct(r['accuracy'])} | "
                     + " | ".join(_pct(r["per_regime"][n]) for n in names) + " |")
    lines += ["", "Test-split confusion (rows: true regime, columns: predicted):", "",
              "| true \\ predicted | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for n, row in zip(names, res["test_confusion"]):
        lines.append(f"| {n} | " + " | ".join(str(v) for v in row) + " |")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class ProbeConfig:
    """``vo-rl probe`` settings: stores, the encoder directory, the config whose splits and regimes
    are used, the classifier and the output folder."""

    data: tuple[str, ...]
    encoder: str
    out: str
    config: str
    section: str = "train"
    model: str = "ridge"

    def __post_init__(self) -> None:
        if not self.data:
            raise UserError("no --data given; expected at least one store with cached embeddings")
        check_choice("--model", self.model, MODELS)


def probe(cfg: ProbeConfig) -> dict[str, Any]:
    """Fit on the training split, score on the test split, write probe.json and probe.md."""
    from vo_rl.encoder.model import read_encoder_meta
    from vo_rl.rl.train import load_train_config
    from vo_rl.streams.splits import resolve_split

    encoder_id = read_encoder_meta(cfg.encoder)["encoder_id"]
    tc = load_train_config(cfg.config, cfg.section)
    regimes = tc.env.loader.schedule.regimes
    stores = vstore.canonical_urls(cfg.data)
    train = load_embeddings(resolve_split(stores, tc.splits, "train", regimes, need_flow=False),
                            encoder_id, regimes)
    test = load_embeddings(resolve_split(stores, tc.splits, "test", regimes, need_flow=False),
                           encoder_id, regimes)
    pipe, reg = fit_probe(train, cfg.model)
    res = {"encoder_id": encoder_id, "data": list(cfg.data), "config": f"{cfg.config}:{cfg.section}",
           **evaluate_probe(pipe, reg, train, test, cfg.model)}
    out = Path(cfg.out)
    atomic.write_json(out / "probe.json", res, indent=2)
    atomic.write_text(out / "probe.md", markdown_text(res))
    return res
