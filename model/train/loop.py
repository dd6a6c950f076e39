"""The training loop: data -> D -> P_G/N_G -> triplets -> losses -> AdamW, with validation on
held-out shapes, periodic checkpoints and resume.

By default local and global features are trained jointly (one backward of pos + w_neg * neg +
w_tri * triplet per step). `train: embedding` with `init_from` is the second of two stages
instead: the encoder of a local-stage checkpoint is frozen (BatchNorm in eval mode, no gradient)
and only the embedding head learns, from the triplet loss.
Same seed, same run: the data of step s depends only on (seed, s) and the torch RNG state is
checkpointed, so a resumed run continues the uninterrupted one.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from model.encoder.checkpoint import load_checkpoint
from model.encoder.resunet import get_model
from model.train import checkpoint as ckpt
from model.train.batch import collate
from model.train.chamfer import cached_chamfer_matrix
from model.train.config import TrainConfig
from model.train.data import TrainShape, fixed_samples, generated, load_real
from model.train.losses import local_loss, triplet_loss
from model.train.pairs import GlobalSets, global_sets
from model.train.plan import Budget, Steps
from model.train.prefetch import Prefetch
from model.train.source import SourceSplit, load_source
from model.train.triplets import Triplet, TripletSampler
from model.train.validate import (
    ValidationSet,
    build_validation,
    evaluate,
    fpfh_extractor,
    torch_extractor,
)
from service.features.invariants import channels

log = logging.getLogger(__name__)

METHOD = "CORSAIR (Sec. IV-A/B): contrastive local + triplet global, joint"
D_SEED = 0  # the samples of D do not depend on the run's seed, so its cache is shared
VAL_DATABASE_GENERATED = 50  # database size for validation on generated shapes only


@dataclass(frozen=True)
class TrainData:
    shapes: list[TrainShape]
    sets: GlobalSets
    validation: ValidationSet
    summary: dict


@dataclass
class TrainResult:
    out: Path
    step: int
    checkpoint: Path
    history: list[dict] = field(default_factory=list)


def build_data(config: TrainConfig) -> TrainData:
    """Training shapes, their D and global sets, and the fixed validation set."""
    dc = config.data
    real_train, real_val, source = _real_shapes(config)
    gen = generated(config.category, dc.generated, dc.generated_seed)
    # A final fit trains on every real shape; validation keeps its queries (now seen in
    # training, so its numbers only watch the run) against the same database as the split's.
    shapes = real_train + (real_val if dc.final_fit else []) + gen
    if len(shapes) < 3:
        raise ValueError("training needs at least 3 shapes (real or generated)")
    clouds = fixed_samples(shapes, dc.chamfer_points, D_SEED)
    dist = cached_chamfer_matrix(dc.cache_dir, clouds, None, dc.chamfer_queries)
    pc = config.pairs
    sets = global_sets(dist, pc.tau_pos, pc.tau_neg, pc.delta_pos, pc.delta_neg)
    if real_val:
        queries, database = real_val, real_train
    else:  # no real shapes: held-out generated seeds against the first generated ones
        queries = generated(config.category, config.val.max_pairs, dc.val_generated_seed)
        database = gen[:VAL_DATABASE_GENERATED]
    vs = build_validation(
        queries[: config.val.max_pairs],
        database,
        points=dc.points,
        chamfer_points=dc.chamfer_points,
        chamfer_queries=dc.chamfer_queries,
        top_fraction=config.val.top_fraction,
        seed=config.val.seed,
        cache_dir=dc.cache_dir,
    )
    folder = config.real_folder()
    summary = {
        "real_folder": str(folder) if folder else None,
        "real_train": len(real_train) + (len(real_val) if dc.final_fit else 0),
        "final_fit": dc.final_fit,
        "generated": len(gen),
        "anchors": len(sets.anchors),
        "mean_positives": float(np.mean([len(p) for p in sets.positives])),
        "mean_negatives": float(np.mean([len(n) for n in sets.negatives])),
        "validation_queries": [s.shape_id for s in queries[: config.val.max_pairs]],
        "validation_database": len(database),
    }
    if source is not None:
        summary["source"] = source.summary()
    return TrainData(shapes, sets, vs, summary)


def _real_shapes(config: TrainConfig) -> tuple[list, list, SourceSplit | None]:
    """(training, held-out) real shapes: data.source's split, the PC15k folder's, or none."""
    dc = config.data
    if dc.source is not None:
        split = load_source(
            dc.source,
            config.category,
            holdout=dc.holdout,
            min_holdout=dc.min_holdout,
            mesh_points=dc.mesh_points,
        )
        return split.train, split.held_out, split
    folder = config.real_folder()
    if folder is None:
        return [], [], None
    train, val = load_real(folder, config.category, dc.val_per_category)
    return train, val, None


def sampler(config: TrainConfig, data: TrainData) -> TripletSampler:
    return TripletSampler(
        data.shapes,
        data.sets,
        real_weight=config.data.real_weight,
        points=config.data.points,
        voxel_size=config.voxel_size,
        augment_params=config.augment,
        pair_params=config.pairs,
        loss_params=config.loss,
        seed=config.seed,
        input_features=config.input_features,
    )


def embedding_step(model, optimizer, triplets: list[Triplet], config: TrainConfig) -> dict:
    """One triplet-loss step of the embedding head on a frozen encoder's bottleneck."""
    batch = collate([v for t in triplets for v in t.views])
    with torch.no_grad():
        bottleneck = model.encode(batch.feats, batch.maps)[-1]
    global_ = model.embedding(bottleneck, batch.batch_s8, batch.num_clouds)
    g = global_.reshape(len(triplets), 3, -1)
    tri = triplet_loss(g[:, 0], g[:, 1], g[:, 2], config.loss.triplet_margin)
    optimizer.zero_grad(set_to_none=True)
    tri.backward()
    if config.optim.grad_clip is not None:
        torch.nn.utils.clip_grad_norm_(model.embedding.parameters(), config.optim.grad_clip)
    optimizer.step()
    with torch.no_grad():
        d_pos = (g[:, 0] - g[:, 1]).norm(dim=1).mean().item()
        d_neg = (g[:, 0] - g[:, 2]).norm(dim=1).mean().item()
    return {"loss": tri.item(), "triplet": tri.item(), "d_pos": d_pos, "d_neg": d_neg,
            "voxels": int(batch.offsets[-1])}  # fmt: skip


def set_mode(model, config: TrainConfig) -> None:
    """Training mode; with a frozen encoder only the embedding head is in it."""
    if config.train == "embedding":
        model.eval()
        model.embedding.train()
    else:
        model.train()


def train_step(model, optimizer, triplets: list[Triplet], config: TrainConfig) -> dict:
    """One forward/backward/step on the triplets' 3B views; the loss terms as floats."""
    if config.train == "embedding":
        return embedding_step(model, optimizer, triplets, config)
    batch = collate([v for t in triplets for v in t.views])
    local, global_ = model(batch.feats, batch.maps, batch.batch_s8, batch.num_clouds)
    pos, neg = [], []
    for k, t in enumerate(triplets):
        f_y, f_p, f_n = (local[batch.rows(3 * k + c)] for c in range(3))
        p, n = local_loss(f_y, f_p, f_n, t, config.loss)
        pos.append(p)
        neg.append(n)
    g = global_.reshape(len(triplets), 3, -1)
    tri = triplet_loss(g[:, 0], g[:, 1], g[:, 2], config.loss.triplet_margin)
    pos_loss, neg_loss = torch.stack(pos).mean(), torch.stack(neg).mean()
    loss = pos_loss + config.loss.negative_weight * neg_loss + config.loss.triplet_weight * tri
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if config.optim.grad_clip is not None:
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip)
    optimizer.step()
    return {
        "loss": loss.item(),
        "pos": pos_loss.item(),
        "neg": neg_loss.item(),
        "triplet": tri.item(),
        "matched": float(np.mean([t.matched for t in triplets])),
        "pairs": float(np.mean([len(t.positives) for t in triplets])),
        "voxels": int(batch.offsets[-1]),
    }


def validate(model, config: TrainConfig, vs: ValidationSet) -> dict:
    model.eval()
    metrics = evaluate(
        torch_extractor(model, config.voxel_size, config.input_features),
        vs,
        config.val.match_radius * config.voxel_size,
        config.val.inlier_ratio,
    )
    set_mode(model, config)
    return metrics


def _resume(out: Path, config: TrainConfig, resume: bool, steps: int | None):
    """(model, config, extra or None): fresh, or from OUT's latest checkpoint."""
    latest = ckpt.latest_checkpoint(out)
    if latest is not None and not resume:
        raise ValueError(f"{out} already holds checkpoints ({latest.name}): pass --resume")
    if latest is None:
        if resume:
            log.info("no checkpoint in %s: starting afresh", out)
        torch.manual_seed(config.seed)
        in_channels = channels(config.input_features)
        model = get_model(config.architecture, config.out_channels, in_channels)
        if config.init_from is not None:
            _initialise(model, config)
        set_mode(model, config)
        return model, config, None
    model, saved, extra = ckpt.load_state(latest)
    set_mode(model, saved)
    if saved.model_copy(update={"steps": config.steps}) != config:
        log.warning("resuming with the config stored in %s, not the one given", latest)
    config = saved if steps is None else saved.model_copy(update={"steps": steps})
    log.info("resuming %s at step %d", latest, extra["step"])
    return model, config, extra


def _initialise(model, config: TrainConfig) -> None:
    """Start from init_from's weights; its architecture and inputs must be this run's."""
    assert config.init_from is not None
    source, encoder, _ = load_checkpoint(config.init_from)
    ours = (config.architecture, config.out_channels, config.voxel_size, config.input_features)
    e = encoder
    theirs = (e.architecture, e.out_channels, e.voxel_size, e.input_features)
    if ours != theirs:
        raise ValueError(f"init_from {config.init_from} is {theirs}, but this run is {ours}")
    model.load_state_dict(source.state_dict())
    log.info("initialised from %s", config.init_from)


def _append(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def train(
    config: TrainConfig,
    out: str | Path,
    *,
    resume: bool = False,
    steps: int | None = None,
    budget: Budget | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train (or resume) in OUT until config.steps (or `steps`), or with a budget until its
    time is spent; returns the last checkpoint."""
    out = Path(out)
    if budget is not None and resume:
        raise ValueError(
            "a run with a time budget starts afresh: its learning rate follows its clock"
        )
    if steps is not None:
        config = config.model_copy(update={"steps": steps})
    model, config, extra = _resume(out, config, resume, steps)
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    plan = budget or Steps(config)
    trained = model.embedding if config.train == "embedding" else model
    optimizer = torch.optim.AdamW(
        trained.parameters(), lr=config.optim.lr, weight_decay=config.optim.weight_decay
    )
    start, history = 0, []
    if extra is not None:
        optimizer.load_state_dict(extra["optimizer"])
        torch.set_rng_state(extra["torch_rng"])
        start, history = extra["step"], list(extra["history"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(config.model_dump_json(indent=2) + "\n")
    data = build_data(config)
    if "source" in data.summary:
        (out / "split.json").write_text(json.dumps(data.summary["source"], indent=2) + "\n")
    baseline = _baseline(out, config, data.validation)
    metric = config.val.best_metric
    best = max((h[metric] for h in history), default=-1.0)

    def validation(step: int) -> None:
        tic = time.perf_counter()
        history.append({"step": step, **validate(model, config, data.validation)})
        plan.validated(time.perf_counter() - tic)
        _append(out / "metrics.jsonl", {"val": history[-1]})
        log.info("validation at step %d: %s", step, history[-1])

    def save(step: int) -> Path:
        recipe = {
            "method": METHOD,
            "config": config.model_dump(mode="json"),
            "step": step,
            "data": data.summary,
            "validation": history[-1] if history else None,
            "baseline_fpfh": baseline,
        }
        if budget is not None:
            recipe["budget_s"] = budget.seconds
        state = {"step": step, "history": history}
        keep = config.keep_checkpoints
        return ckpt.save_state(out, model, optimizer, config, recipe, state, keep)

    with Prefetch(sampler(config, data), config.batch, config.data_workers, start) as draw:
        if start == 0:
            validation(0)
        path = ckpt.latest_checkpoint(out)
        if budget is None and plan.last(start):  # nothing to do: steps <= the checkpoint's
            return TrainResult(out, start, path or save(start), history)
        draw.wait(start)  # the workers have started: the clock of training starts now
        bar = plan.begin(start, progress)
        window: list[dict] = []
        step, tic = start, time.perf_counter()
        while True:
            lr = config.optim.lr * plan.lr_factor(step)
            for group in optimizer.param_groups:
                group["lr"] = lr
            window.append(train_step(model, optimizer, draw.get(step), config))
            step += 1
            last = plan.last(step)
            if step % config.log_every == 0 or last:
                record = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
                seconds = (time.perf_counter() - tic) / len(window)
                record |= {"step": step, "lr": lr, "sec_per_step": seconds}
                _append(out / "metrics.jsonl", record)
                plan.show(bar, step, record["loss"])
                log.info("step %d: %s", step, {k: round(v, 4) for k, v in record.items()})
                window, tic = [], time.perf_counter()
            validated = plan.validate(step) or last
            if validated:
                validation(step)
            if validated or step % config.checkpoint_every == 0:
                path = save(step)
                if validated and history[-1][metric] > best:
                    best = history[-1][metric]
                    ckpt.mark_best(out, path)
            if last:
                break
    bar.close()
    return TrainResult(out, step, path, history)


def _baseline(out: Path, config: TrainConfig, vs: ValidationSet) -> dict | None:
    """FPFH on the same validation pairs, computed once per OUT (baseline_fpfh.json)."""
    path = out / "baseline_fpfh.json"
    if not config.val.fpfh_baseline:
        return None
    if path.is_file():
        return json.loads(path.read_text())
    radius = config.val.match_radius * config.voxel_size
    metrics = evaluate(fpfh_extractor(config.voxel_size), vs, radius, config.val.inlier_ratio)
    path.write_text(json.dumps(metrics, indent=2) + "\n")
    log.info("FPFH baseline on the validation pairs: %s", metrics)
    return metrics
