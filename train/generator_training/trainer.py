"""Training the music-to-dance generator (the paper's Eq. 6) on fixed-length windows.

Reads top to bottom: data -> model -> optimiser -> step loop (checkpoints, CSV log, val
loss) -> per-style mean embeddings -> RUN_DIR/generator.safetensors. Data order depends only
on (seed, epoch), so a resumed run continues exactly where the stopped one was."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from generator.contract import skeleton
from generator.contract.errors import InputError
from generator.model import DanceDecoder, DanceModel, GeneratorConfig
from generator.sampling import save_generator
from generator.style import normalized_clip, reference_embedding
import train.run.distributed as distributed
from train.run.loop import TrainingRun, seed_everything, warmup_cosine
from train.data.datasets import DanceClip, stratified_split, synthetic_foot_slide
from train.generator_training.motion_gan import (
    MotionDiscriminator,
    MotionStyleClassifier,
    discriminator_loss,
    generator_adv_loss,
)
from train.data.windows import Augment, ClipWindows

SOURCES = ("synthetic", "ballroom", "aist", "openpose")
LOSS_FIELDS = (
    "loss",
    "rcon",
    "rcon_init",
    "kl_init",
    "velocity",
    "speed",
    "kinetic",
    "travel",
    "spread",
    "accel",
    "spectrum",
    "prior",
    "moves",
    "follow",
    "style",
    "adv",
    "disc",
    "style_cls",
    "critic",
)
CRITIC_WARMUP = 200
WEIGHTS_NAME = "generator.safetensors"
LOG_FIELDS = ["step", "epoch", "lr", *LOSS_FIELDS, "val_loss", "val_rcon", "seconds"]


@dataclass
class GeneratorTrainConfig:
    steps: int = 3000
    epochs: int | None = None  # when set, at most this many passes over the windows
    batch_size: int = 16
    lr: float = 2e-3
    weight_decay: float = 0.01
    warmup: int = 100
    grad_clip: float = 1.0
    stride: int | None = None  # window stride (default: half a window)
    save_every: int = 100
    eval_every: int = 100
    val_batches: int = 4
    contrastive: bool = True
    seed: int = 0
    threads: int = 1
    critics_judge: str = "prior"  # with moves: the critics judge the dance of moves drawn from the prior
    # ("prior", what generation dances) or of the target's own moves


def load_clips(
    data: str | Path, source: str, cache_dir: str | Path | None = None
) -> tuple[list[DanceClip], list[DanceClip]]:
    """(train clips, held-out clips) of a data set; ``cache_dir`` keeps ballroom music features."""
    from train.data import datasets

    if source == "synthetic":
        return datasets.load_synthetic(data, "train"), datasets.load_synthetic(data, "val")
    if source == "ballroom":
        return (
            datasets.load_ballroom(data, "train", cache_dir=cache_dir),
            datasets.load_ballroom(data, "test", cache_dir=cache_dir),
        )
    if source == "aist":
        return datasets.load_aist(data, "train"), datasets.load_aist(data, "val")
    if source == "openpose":
        clips = datasets.load_openpose_folder(data)
        split = stratified_split([c.song for c in clips], [c.style for c in clips])
        return [c for c in clips if split[c.song] == "train"], [c for c in clips if split[c.song] != "train"]
    raise InputError(None, f"unknown --source {source!r}; choose one of {', '.join(SOURCES)}")


def style_order(clips: list[DanceClip]) -> list[str]:
    """Styles in order of first appearance (the synthetic set lists popping, locking, anime)."""
    return list(dict.fromkeys(c.style for c in clips))


def pixel_layout(clips: list[DanceClip]) -> dict:
    """Where the training dancers stand in their frames (fractions of width / height)."""
    centres, heights = [], []
    for c in clips:
        kp, cf, (w, h) = c.poses.keypoints, c.poses.confidence, c.poses.size
        centres.append(skeleton.body_centre(kp, cf) / np.asarray([w, h], np.float32))
        heights.append(skeleton.body_scale(kp, cf) / h)
    return {"centre": [float(v) for v in np.median(centres, axis=0)], "height": float(np.median(heights))}


def collate(items: list[dict]) -> dict:
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def reference_order(styles: torch.Tensor, clips: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """For each window, another window of the same style in the batch (another song when one
    exists), so the style embedding learns the style, not this window's choreography."""
    n = len(styles)
    ref = torch.arange(n)
    for i in range(n):
        same = (styles == styles[i]) & (torch.arange(n) != i)
        other_song = same & (clips != clips[i])
        pool = torch.nonzero(other_song if other_song.any() else same).flatten()
        if len(pool):
            ref[i] = pool[torch.randint(len(pool), (1,), generator=g)]
    return ref


def batch_losses(
    model: DanceModel, batch: dict, g: torch.Generator, contrastive: bool, share: slice = slice(None)
) -> dict:
    """Losses of the rows ``share`` of ``batch``; references are paired over the whole batch, so
    every rank of a DDP run pairs exactly as one process does."""
    B, T = batch["poses"].shape[:2]
    dance = batch["poses"].reshape(B, T, -1)
    ref = reference_order(batch["style"], batch["clip"], g)
    return model(
        batch["features"][share],
        dance[share],
        (batch["confidence"][share] > 0).float(),
        dance[ref][share],
        batch["style"][share],
        contrastive=contrastive,
    )


@torch.no_grad()
def validate(model: DanceModel, val: ClipWindows, tcfg: GeneratorTrainConfig) -> dict:
    with torch.random.fork_rng():  # a fixed validation draw must not reset the training RNG
        return _validate(model, val, tcfg)


def _validate(model: DanceModel, val: ClipWindows, tcfg: GeneratorTrainConfig) -> dict:
    model.eval()
    g = torch.Generator().manual_seed(12345)
    order = torch.randperm(len(val), generator=g)[: tcfg.val_batches * tcfg.batch_size]
    sums, n = {"loss": 0.0, "rcon": 0.0}, 0
    torch.manual_seed(12345)
    for b in range(0, len(order), tcfg.batch_size):
        out = batch_losses(model, collate([val[int(i)] for i in order[b : b + tcfg.batch_size]]), g, True)
        for k in sums:
            sums[k] += float(out[k])
        n += 1
    model.train()
    return {k: v / max(n, 1) for k, v in sums.items()}


@torch.no_grad()
def style_means(model: DanceModel, clips: list[DanceClip], names: list[str]) -> np.ndarray:
    """Mean style embedding of each style's training clips (what a style name stands for)."""
    model.eval()
    producer, cfg = model.style_producer, model.cfg
    embs = {n: [] for n in names}
    for c in clips:
        embs[c.style].append(reference_embedding(producer, normalized_clip(c.poses, cfg.fps), cfg.window))
    return np.stack([np.mean(embs[n], axis=0) for n in names]).astype(np.float32)


NEW_MOVE_STD = 0.09  # new guide columns of a move vocabulary started from a file without one: the LSTM's
# own scale, so it is heard from the start
NOISE_INPUTS = ("decoder.lstm.weight_ih_l0", "decoder.lstm.weight_ih_l0_reverse")


MOVE_FIT_WINDOWS = 4000  # windows whose spans the move vocabulary is clustered from


def fit_moves(model: DanceModel, dance: torch.Tensor, seed: int = 0) -> None:
    """Set the move vocabulary's codes: k-means of the span motion of training windows ``dance``
    (N, T, 42), and for each cluster its member span nearest the centroid (a real move: a mean of
    steps to the left and to the right would stand still)."""
    from sklearn.cluster import KMeans

    motion = model.moves.span_motion(dance).flatten(0, 1).numpy()
    km = KMeans(n_clusters=model.cfg.moves, n_init=3, random_state=seed).fit(motion)
    centres = km.cluster_centers_
    members = [np.flatnonzero(km.labels_ == k) for k in range(len(centres))]
    codes = np.stack([motion[m[np.argmin(((motion[m] - c) ** 2).sum(1))]] for m, c in zip(members, centres)])
    model.moves.codebook.copy_(torch.from_numpy(codes.astype(np.float32)))


def move_windows(windows: ClipWindows, seed: int = 0) -> torch.Tensor:
    """(N, T, 42) training windows for fit_moves (at most MOVE_FIT_WINDOWS), as the augmentation
    serves them (mirrored ones included)."""
    pick = torch.randperm(len(windows), generator=torch.Generator().manual_seed(seed))[:MOVE_FIT_WINDOWS]
    return torch.stack([windows[int(i)]["poses"].flatten(1) for i in pick])


def init_config(path: str | Path) -> GeneratorConfig:
    """The config of a generator file that a run starts from (``--init``)."""
    from generator.contract.weights import load_weights

    _, config, _ = load_weights(path, "generator")
    return GeneratorConfig.from_dict(config)


def load_init(model: DanceModel, path: str | Path, new_noise_std: float = 0.0) -> None:
    """Start ``model`` from a trained generator file: every tensor is copied; a narrower noise
    guide input (``z_noise``) grows columns of N(0, ``new_noise_std``) (0: zeros, the file's
    model exactly) and the move vocabulary, when the file has none, keeps its initialisation."""
    from generator.contract.weights import load_weights

    tensors, _, _ = load_weights(path, "generator")
    theirs = {k[6:]: v.float() for k, v in tensors.items() if k.startswith("model.")}
    own = model.state_dict()
    unexpected = sorted(set(theirs) - set(own))
    missing = sorted(k for k in set(own) - set(theirs) if not k.startswith("moves."))
    if unexpected or missing:
        raise InputError(
            Path(path), f"weights do not fit the model: missing {missing[:3]}, unexpected {unexpected[:3]}"
        )
    for name, t in theirs.items():
        want = own[name].shape
        if name in NOISE_INPUTS and t.shape[0] == want[0] and t.shape[1] <= want[1]:
            t = torch.cat([t, torch.randn(t.shape[0], want[1] - t.shape[1]) * new_noise_std], 1)
        if t.shape != want:
            raise InputError(
                Path(path),
                f"weights do not fit the model: {name} has shape {tuple(t.shape)}, model wants {tuple(want)}",
            )
        own[name] = t
    model.load_state_dict(own)


def train(
    data: str | Path,
    run_dir: str | Path,
    tcfg: GeneratorTrainConfig | None = None,
    mcfg: GeneratorConfig | None = None,
    source: str = "synthetic",
    resume: bool = False,
    export: str | Path | None = None,
    progress: bool | None = None,
    clips: tuple[list[DanceClip], list[DanceClip]] | None = None,
    init: str | Path | None = None,
    fresh_decoder: bool = False,
    refit_moves: bool = False,
    recipe: dict | None = None,
) -> Path:
    """Train; returns RUN_DIR/generator.safetensors. ``export``: also write the fp16 file.
    ``clips``: (train, val) clips to use instead of loading ``data``. ``init``: a generator file
    to start from (a fresh optimiser; the critics learn alone for CRITIC_WARMUP steps);
    ``fresh_decoder``: with ``init``, the Bi-LSTM decoder starts afresh (the rest from the file);
    ``refit_moves``: with ``init``, the move vocabulary is fitted anew to this data set's
    windows (new dances, new moves) instead of kept from the file. ``recipe``: the recipe name,
    hash and stage that the weights' metadata records."""
    tcfg, mcfg = tcfg or GeneratorTrainConfig(), mcfg or GeneratorConfig()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(tcfg.seed, tcfg.threads)
    dist = distributed.init(device="cpu")  # torchrun: one rank per process (gloo); else a single process
    per_rank = distributed.split_batch(tcfg.batch_size, dist)
    share = slice(dist.rank * per_rank, (dist.rank + 1) * per_rank)

    # --- data ---------------------------------------------------------------------------
    train_clips, val_clips = clips or load_clips(data, source, run_dir / "feature_cache")
    if not train_clips:
        raise InputError(data, "no training clips found")
    names = style_order(train_clips)
    mcfg.styles = names
    style_to_id = {n: i for i, n in enumerate(names)}
    windows = ClipWindows(train_clips, mcfg.window, tcfg.stride, style_to_id, Augment(), seed=tcfg.seed)
    val_clips = [c for c in val_clips if c.style in style_to_id]
    val = (
        ClipWindows(val_clips, mcfg.window, mcfg.window // 2, style_to_id, Augment.none(), windows.stats)
        if val_clips
        else None
    )
    if len(windows) < tcfg.batch_size:
        raise InputError(
            data,
            f"only {len(windows)} training windows of {mcfg.window} frames; need at least a batch ({tcfg.batch_size})",
        )
    per_epoch = len(windows) // tcfg.batch_size
    total = tcfg.steps if tcfg.epochs is None else min(tcfg.steps, tcfg.epochs * per_epoch)

    # --- model and optimiser ----------------------------------------------------------
    model = DanceModel(mcfg)
    if init is not None:
        load_init(model, init, new_noise_std=NEW_MOVE_STD if mcfg.moves else 0.0)
        if fresh_decoder:  # a trained Bi-LSTM learns a new input slowly (it learnt to ignore the moves)
            model.decoder = DanceDecoder(mcfg)
    if model.moves is not None and not resume and (refit_moves or not model.moves.codebook.any()):
        fit_moves(
            model, move_windows(windows, tcfg.seed), tcfg.seed
        )  # a resumed run gets its codebook from the checkpoint
    net = distributed.wrap_model(model, dist)  # DDP when world > 1: gradients averaged over ranks
    opt = torch.optim.AdamW(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    models, optimizers = {"model": model}, {"opt": opt}
    disc = disc_net = None
    if mcfg.lambda_adv > 0:  # the sequence discriminator (train.generator_training.motion_gan)
        disc = MotionDiscriminator(len(names))
        disc_net = distributed.wrap_model(disc, dist)
        opt_d = torch.optim.Adam(disc.parameters(), lr=disc.cfg.lr, betas=disc.cfg.betas)
        models["disc"], optimizers["opt_d"] = disc, opt_d
    critic = critic_net = None
    if (
        mcfg.lambda_style_cls > 0
    ):  # the style critic (train.generator_training.motion_gan), trained on the choreographies only
        critic = MotionStyleClassifier(len(names))
        critic_net = distributed.wrap_model(critic, dist)
        opt_c = torch.optim.Adam(critic.parameters(), lr=critic.cfg.lr, betas=critic.cfg.betas)
        models["critic"], optimizers["opt_c"] = critic, opt_c

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: warmup_cosine(step, total, tcfg.warmup))
    pair_rng = torch.Generator().manual_seed(tcfg.seed + 1)
    meta = {
        "train_config": asdict(tcfg),
        "source": source,
        "data": str(data),
        "train_songs": sorted({c.song for c in train_clips}),
        "layout": pixel_layout(train_clips),
    }
    if recipe is not None:
        meta["recipe"] = recipe
    slide = synthetic_foot_slide(data) if source == "synthetic" else None
    if slide and all(n in slide for n in names):
        meta["foot_slide"] = [slide[n] for n in names]
    path = run_dir / WEIGHTS_NAME
    run = TrainingRun(
        run_dir,
        total,
        models,
        optimizers,
        LOG_FIELDS,
        schedulers={"sched": sched, "pairs": pair_rng},
        write_weights=lambda step: _write_weights(path, model, windows, names, train_clips, meta),
        save_every=tcfg.save_every,
        dist=dist,
        desc="generator",
        progress=progress,
        extra={"styles": names, "critic_steps": 0, "disc_steps": 0},
        optional=("critic", "opt_c"),
    )
    step = run.resume() if resume else 0
    # The critic learns for CRITIC_WARMUP steps before the generator is judged by it; its count
    # is saved with each checkpoint (a run that adds the critic when resuming starts at 0).

    # --- the loop -----------------------------------------------------------------------
    started = time.time()
    model.train()
    while run.keep_going(step):
        epoch, k = divmod(step, per_epoch)
        windows.set_epoch(epoch)
        order = torch.randperm(len(windows), generator=torch.Generator().manual_seed(tcfg.seed * 7919 + epoch))
        idx = order[k * tcfg.batch_size : (k + 1) * tcfg.batch_size]
        batch = collate([windows[int(i)] for i in idx])
        out = batch_losses(net, batch, pair_rng, tcfg.contrastive, share)
        loss = out["loss"]
        B, T = batch["poses"].shape[:2]
        real = batch["poses"].reshape(B, T, -1)[share]
        music, style = batch["features"][share], batch["style"][share]
        # with moves: the dance of moves drawn from the prior, unless told to judge the target's own
        judged = out["pred"] if tcfg.critics_judge == "target" else out.get("pred_prior", out["pred"])
        if critic is not None and run.extra["critic_steps"] >= CRITIC_WARMUP:
            out["style_cls"] = F.cross_entropy(critic_net(judged, mcfg.fps), style.long())
            loss = loss + mcfg.lambda_style_cls * out["style_cls"]
        # A fresh discriminator beside a trained generator (--init) learns alone first, like the critic.
        if disc is not None and (init is None or run.extra.get("disc_steps", 0) >= CRITIC_WARMUP):
            out["adv"] = generator_adv_loss(disc_net(judged, music, style, mcfg.fps))
            loss = loss + mcfg.lambda_adv * out["adv"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
        opt.step()
        sched.step()
        if disc is not None:  # then the discriminator, on the same windows
            out["disc"] = discriminator_loss(
                disc_net(real, music, style, mcfg.fps), disc_net(judged.detach(), music, style, mcfg.fps)
            )
            opt_d.zero_grad(set_to_none=True)
            out["disc"].backward()
            opt_d.step()
            run.extra["disc_steps"] = run.extra.get("disc_steps", 0) + 1
        if critic is not None:
            out["critic"] = F.cross_entropy(critic_net(real, mcfg.fps), style.long())
            opt_c.zero_grad(set_to_none=True)
            out["critic"].backward()
            opt_c.step()
            run.extra["critic_steps"] += 1
        step += 1
        row = {"step": step, "epoch": epoch, "lr": sched.get_last_lr()[0], "seconds": round(time.time() - started, 1)}
        row.update(
            {k: round(distributed.all_reduce_mean(out[k].detach(), dist).item(), 5) for k in LOSS_FIELDS if k in out}
        )
        postfix = None
        if val is not None and (step % tcfg.eval_every == 0 or step == total):
            v = validate(model, val, tcfg)
            row.update(val_loss=round(v["loss"], 5), val_rcon=round(v["rcon"], 5))
            postfix = {"loss": row["loss"], "val": row["val_loss"]}
        run.end_step(step, row, postfix)
    run.finish(step)
    if export is not None and dist.is_main:
        model_file_fp16(path, export)
    return path


def _write_weights(path, model, windows, names, train_clips, meta) -> Path:
    was_training = model.training
    means = style_means(model, train_clips, names)
    save_generator(path, model, windows.stats, names, means, meta["layout"], extra=meta)
    model.train(was_training)
    return path


def model_file_fp16(src: str | Path, dst: str | Path, home_pull: float | None = None) -> None:
    """The shipped form of a trained generator file: the same content in fp16 (and, when
    given, the ``home_pull`` that long-term generation uses; it is not a training setting)."""
    from generator.contract.weights import load_weights, save_weights

    tensors, config, extra = load_weights(src, "generator")
    if home_pull is not None:
        config = {**config, "home_pull": float(home_pull)}
    save_weights(dst, tensors, "generator", config, extra, dtype=torch.float16)
