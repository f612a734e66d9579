"""Training the detector: ``topnet train`` (one process, or several under torchrun).

The paper's recipe (section 4): SGD with momentum 0.9, the learning rate cut by 10 after
200k and 300k of 350k iterations (here the same fractions of ``--iters``), an optional linear
warm-up, flip about x and rotation in [-15, 15] degrees applied before gridding, Van merged
into Car and Person_sitting into Pedestrian, boxes kept only with all corners in the grid.

What a run writes in RUN_DIR::

    checkpoints/last.pt            every --checkpoint-every iterations and at the end
    checkpoints/iter_0005000.pt    kept copies, every --checkpoint-every iterations
    model.pt                       the exported model (weights and configuration) at the end
    train_log.csv                  iteration, learning rate, loss terms, it/s
    val_log.csv                    iteration, KITTI BEV AP11 / AP40 per class and difficulty
    config.json                    the model and training configuration, for people

A training checkpoint is a model file (topnet_ros.detector.checkpoint) plus the optimiser,
the schedule, the iteration, the training configuration and each process's torch RNG
states; it loads with ``torch.load(weights_only=True)``. Resuming is exact: samples are keyed
by (seed, epoch, index) and the order of frames by (seed, epoch), so a run of N iterations
and a run stopped at N/2 and resumed give the same weights bit for bit on a CPU.

Data loading: DataLoader worker processes read and grid the frames (numba), so the model
is not kept waiting; validation frames are gridded once into an optional cache.

Multi-GPU: ``torchrun --nproc_per_node G -m topnet_ros train ...``; every process trains on
its share of each global batch (``--batch`` per process) under DistributedDataParallel
(NCCL on CUDA, gloo on CPU), rank 0 writes logs and checkpoints.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from topnet_ros.config import ModelConfig, model_preset, with_detector_settings
from topnet_ros.data.dataset import DetectionDataset, GridFrameDataset, collate
from topnet_ros.data.kitti import list_frames, resolve_split_dir
from topnet_ros.detector.checkpoint import (
    model_file_dict,
    model_from_checkpoint,
    read_checkpoint,
    save_checkpoint,
    save_model,
)
from topnet_ros.detector.model import DetectorLosses, TopNetDetector
from topnet_ros.detector.targets import FrameTargets
from topnet_ros.errors import ConfigError, DataError, ModelError, TopnetError
from topnet_ros.pipeline import cpu_has_fast_bf16, resolve_device

# The paper's schedule: 350k iterations, x0.1 after 200k and after 300k.
PAPER_ITERATIONS = 350_000
PAPER_MILESTONES = (200_000, 300_000)
PAPER_LR_FROM_SCRATCH = 1e-3  # the ResNet pretraining rate
PAPER_LR_FINE_TUNE = 5e-4  # "lowered by a factor of 2" when starting from trained weights
PRECISIONS = ('auto', 'fp32', 'bf16')
LOSS_TERMS = ('rpn_objectness', 'rpn_box', 'classification', 'axis_box', 'rotated_box',
              'heading', 'total')  # fmt: skip
_SHORT = {'rpn_objectness': 'rpn_obj', 'rpn_box': 'rpn_box', 'classification': 'cls',
          'axis_box': 'v', 'rotated_box': 'u', 'heading': 'head', 'total': 'loss'}  # fmt: skip
CHECKPOINT_KIND = 'training'


# ---------------------------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class TrainConfig:
    """How a run trains (saved in every checkpoint; the model's own config travels apart).

    Attributes:
        iters: total iterations (steps of the optimiser).
        batch_size: frames per step and process.
        lr: base learning rate (None: 1e-3 from scratch, 5e-4 from --init-from weights).
        momentum: SGD momentum.
        weight_decay: L2 penalty on the weights.
        warmup_iters: linear warm-up of the learning rate over this many iterations.
        clip_grad_norm: clip the gradient norm to this (0: off).
        seed: seeds the weights, the frame order, the augmentation and the samplers.
        augment: flip and rotate the training frames.
        max_rotation_deg: rotation range of the augmentation.
        val_every: validate every this many iterations (0: only at the end).
        checkpoint_every: write last.pt and a kept copy every this many iterations.
        log_every: write a train_log.csv row (window means) every this many iterations.
        workers: DataLoader worker processes per training process (0: grid in-process).
        precision: 'auto' (bf16 autocast where the hardware computes bf16 natively), 'fp32'
            or 'bf16'.
        sensor_height: velodyne height above the ground, m.
    """

    iters: int = PAPER_ITERATIONS
    batch_size: int = 1
    lr: float | None = None
    momentum: float = 0.9
    weight_decay: float = 0.0
    warmup_iters: int = 0
    clip_grad_norm: float = 10.0
    seed: int = 0
    augment: bool = True
    max_rotation_deg: float = 15.0
    val_every: int = 5000
    checkpoint_every: int = 5000
    log_every: int = 20
    workers: int = 2
    precision: str = 'auto'
    sensor_height: float = 1.73

    def __post_init__(self) -> None:
        counts = {'iters': 1, 'batch_size': 1, 'warmup_iters': 0, 'val_every': 0,
                  'checkpoint_every': 1, 'log_every': 1, 'workers': 0}  # fmt: skip
        for name, low in counts.items():
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ConfigError(f'train: {name} must be an integer >= {low}, got {value!r}')
        if self.lr is not None and not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f'train: lr must be > 0, got {self.lr}')
        for name in ('momentum', 'weight_decay', 'clip_grad_norm', 'max_rotation_deg'):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f'train: {name} must be >= 0, got {value}')
        if self.precision not in PRECISIONS:
            raise ConfigError(f'train: precision must be one of {list(PRECISIONS)}, got '
                              f'{self.precision!r}')  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        """Plain types, for checkpoints."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Inverse of to_dict; unknown keys are an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f'train config: unknown fields {unknown}')
        return cls(**dict(data))


def milestones(iters: int) -> tuple[int, int]:
    """The iterations after which the learning rate drops 10x: 200k/350k and 300k/350k."""
    return tuple(round(iters * m / PAPER_ITERATIONS) for m in PAPER_MILESTONES)  # type: ignore[return-value]


@dataclass(frozen=True)
class StepSchedule:
    """The learning rate at each iteration: warm-up, then x0.1 at each milestone.

    ``lr(i)`` is the rate of the step that makes iteration i + 1 (i counts steps taken).
    """

    base_lr: float
    iters: int
    warmup_iters: int = 0
    gamma: float = 0.1

    @property
    def milestones(self) -> tuple[int, int]:
        """The two drop points (iterations)."""
        return milestones(self.iters)

    def lr(self, iteration: int) -> float:
        """The learning rate of step ``iteration`` (0-based)."""
        drops = sum(iteration >= m for m in self.milestones)
        rate = self.base_lr * self.gamma**drops
        if iteration < self.warmup_iters:
            rate *= (iteration + 1) / self.warmup_iters
        return rate

    def state_dict(self) -> dict[str, Any]:
        """Plain values, for checkpoints."""
        return asdict(self)


# ---------------------------------------------------------------------------------------------
# Which frames each step sees


def epoch_order(n_frames: int, seed: int, epoch: int) -> np.ndarray:
    """(n_frames,) int64: the frame order of ``epoch`` (a permutation drawn from seed, epoch)."""
    return np.random.default_rng([int(seed), int(epoch), 0x0DE7]).permutation(n_frames)


class StepSampler(torch.utils.data.Sampler):
    """(epoch, index) keys of this process's frames for steps ``start`` .. ``iters - 1``.

    The run walks one endless sequence of epochs, each a fresh permutation of the frames;
    step s takes positions ``s * W * B .. (s + 1) * W * B - 1`` of it, process r the slice
    ``r * B .. (r + 1) * B - 1`` of those (W processes, B frames per process). A step's
    frames therefore depend only on (seed, step), not on where a run was resumed, and the
    processes of one step see different frames.
    """

    def __init__(
        self,
        n_frames: int,
        batch_size: int,
        seed: int,
        start: int,
        iters: int,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if n_frames < 1:
            raise DataError('training needs at least one frame')
        self.n_frames, self.batch_size, self.seed = n_frames, batch_size, seed
        self.start, self.iters, self.rank, self.world_size = start, iters, rank, world_size

    def __len__(self) -> int:
        return max(self.iters - self.start, 0) * self.batch_size

    def __iter__(self) -> Iterator[tuple[int, int]]:
        cached: tuple[int, np.ndarray] = (-1, np.zeros(0, np.int64))
        for step in range(self.start, self.iters):
            first = (step * self.world_size + self.rank) * self.batch_size
            for position in range(first, first + self.batch_size):
                epoch, slot = divmod(position, self.n_frames)
                if cached[0] != epoch:
                    cached = (epoch, epoch_order(self.n_frames, self.seed, epoch))
                yield epoch, int(cached[1][slot])


# ---------------------------------------------------------------------------------------------
# Processes


@dataclass(frozen=True)
class DistContext:
    """This process's place in a (possibly one-process) run."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device('cpu')

    @property
    def distributed(self) -> bool:
        """True under torchrun with more than one process."""
        return self.world_size > 1

    @property
    def main(self) -> bool:
        """True on the process that writes logs and checkpoints."""
        return self.rank == 0


def setup_distributed(device: str = 'auto') -> DistContext:
    """Join the torchrun process group when WORLD_SIZE > 1 (NCCL on CUDA, else gloo)."""
    world_size = int(os.environ.get('WORLD_SIZE', '1'))
    rank = int(os.environ.get('RANK', '0'))
    local_rank = int(os.environ.get('LOCAL_RANK', '0'))
    dev = resolve_device(device)
    if world_size <= 1:
        return DistContext(0, 1, 0, dev)
    import torch.distributed as dist

    if dev.type == 'cuda':
        if local_rank >= torch.cuda.device_count():
            raise ConfigError(f'LOCAL_RANK {local_rank} but only {torch.cuda.device_count()} '
                              f'CUDA devices here')  # fmt: skip
        dev = torch.device('cuda', local_rank)
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group('nccl' if dev.type == 'cuda' else 'gloo')
    return DistContext(rank, world_size, local_rank, dev)


def _autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    if precision == 'fp32':
        return None
    if precision == 'bf16':
        return torch.bfloat16
    # auto: bf16 where the hardware has it (bench/bench_train.py measures the gain).
    if device.type == 'cuda':
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    return torch.bfloat16 if cpu_has_fast_bf16() else None


def _rng_state(device: torch.device) -> dict[str, Any]:
    state: dict[str, Any] = {'torch': torch.get_rng_state()}
    if device.type == 'cuda':
        state['cuda'] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: Mapping[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state['torch'])
    if device.type == 'cuda' and 'cuda' in state:
        torch.cuda.set_rng_state(state['cuda'], device)


# ---------------------------------------------------------------------------------------------
# Logs


class CsvLog:
    """A CSV file written row by row; on resume, rows past the checkpoint are dropped."""

    def __init__(self, path: Path, columns: Sequence[str], resume_at: int | None) -> None:
        self.path, self.columns = path, list(columns)
        kept: list[dict[str, str]] = []
        if resume_at is not None and path.is_file():
            with path.open(newline='') as f:
                kept = [r for r in csv.DictReader(f) if int(r['iteration']) <= resume_at]
        with path.open('w', newline='') as f:
            writer = csv.DictWriter(f, self.columns, extrasaction='ignore')
            writer.writeheader()
            writer.writerows(kept)

    def write(self, row: Mapping[str, Any]) -> None:
        """Append one row (floats with 6 significant digits)."""
        clean = {k: f'{v:.6g}' if isinstance(v, float) else v for k, v in row.items()}
        with self.path.open('a', newline='') as f:
            csv.DictWriter(f, self.columns, extrasaction='ignore').writerow(clean)


def val_columns(class_names: Sequence[str]) -> list[str]:
    """Columns of val_log.csv: iteration, then <class>_<ap11|ap40>_<easy|moderate|hard>."""
    from topnet_ros.evaluate import DIFFICULTIES, KITTI_CLASSES

    scored = [c for c in KITTI_CLASSES if c in class_names]
    return ['iteration'] + [f'{c}_{m}_{d}' for c in scored for m in ('ap11', 'ap40')
                            for d in DIFFICULTIES]  # fmt: skip


# ---------------------------------------------------------------------------------------------
# The run


@dataclass(frozen=True)
class TrainResult:
    """What a run ends with."""

    model: TopNetDetector  # the trained model (unwrapped), in train mode
    iteration: int
    run_dir: Path
    last_checkpoint: Path | None
    exported: Path | None
    validation: list[dict[str, Any]]  # val_log rows of this run


def split_frames(split_dir: Path, imageset: str | None, default: str) -> list[str]:
    """Frames of ``imageset`` ('none': no frames); with none given, ImageSets/<default>.txt
    where it exists, else every frame for 'train' and no frames for 'val'."""
    if imageset is not None:
        return [] if str(imageset).lower() == 'none' else list_frames(split_dir, imageset)
    for candidate in (split_dir.parent / 'ImageSets', split_dir / 'ImageSets'):
        if (candidate / f'{default}.txt').is_file():
            return list_frames(split_dir, default)
    return list_frames(split_dir) if default == 'train' else []


def _digest(frame_ids: Sequence[str]) -> str:
    return hashlib.sha1('\n'.join(frame_ids).encode()).hexdigest()[:16]


def _to_targets(boxes: Sequence[Any], num_classes: int, device: torch.device) -> list:
    return [FrameTargets.from_boxes(b, num_classes, device) for b in boxes]


def _loader(
    dataset: torch.utils.data.Dataset,
    sampler: StepSampler,
    config: TrainConfig,
    seed: int,
    pin_memory: bool,
) -> torch.utils.data.DataLoader:
    # A private generator: creating the loader's iterator must not draw from torch's global
    # RNG, which the detector's samplers use (exact resume).
    generator = torch.Generator().manual_seed(seed)
    return torch.utils.data.DataLoader(
        dataset, batch_size=config.batch_size, sampler=sampler, num_workers=config.workers,
        collate_fn=collate, generator=generator, pin_memory=pin_memory,
        persistent_workers=False, prefetch_factor=2 if config.workers else None,
    )  # fmt: skip


def _resolve_model(
    model_config: ModelConfig | None,
    init_from: Path | None,
    resume_content: Mapping[str, Any] | None,
    device: torch.device,
) -> tuple[TopNetDetector, str]:
    """The model to train: resumed, initialised from a file, or fresh; and where from."""
    if resume_content is not None:
        loaded = model_from_checkpoint(resume_content, device, 'last.pt')
        if model_config is not None and model_config != loaded.config:
            raise ConfigError(f'--resume: the run trains {loaded.config.name!r}; the preset '
                              f'{model_config.name!r} differs (leave --preset out)')  # fmt: skip
        return loaded.model, 'resumed'
    if init_from is not None:
        content = read_checkpoint(init_from)
        loaded = model_from_checkpoint(content, device, str(init_from))
        if model_config is None or model_config == loaded.config:
            return loaded.model, f'weights of {init_from}'
        return _weights_into(model_config, loaded, init_from, device), (
            f'weights of {init_from} in the preset {model_config.name!r}'
        )
    config = model_config if model_config is not None else model_preset('default')
    return TopNetDetector(config).to(device), 'fresh weights'


def _weights_into(
    config: ModelConfig, loaded: Any, source: Path, device: torch.device
) -> TopNetDetector:
    """A model of ``config`` holding the weights of ``loaded`` (the next chunk of a run whose
    preset gained training-only options, such as a new matching rule).

    The grid, features, normalisation and classes must be the file's and every weight must
    fit exactly; otherwise the preset is a different model and training it from these
    weights would silently lose them.
    """
    old = loaded.config
    same = {'grid': config.grid == old.grid, 'features': config.features == old.features,
            'class_names': config.class_names == old.class_names}  # fmt: skip
    differ = [name for name, ok in same.items() if not ok]
    if differ:
        raise ConfigError(f'--init-from {source}: the preset {config.name!r} has another '
                          f'{", ".join(differ)} than the file\'s model (leave --preset out to '
                          f'train the file\'s model)')  # fmt: skip
    model = TopNetDetector(config, loaded.feature_set).to(device)
    try:
        model.load_state_dict(loaded.model.state_dict(), strict=True)
    except RuntimeError as err:
        raise ConfigError(f'--init-from {source}: its weights do not fit the preset '
                          f'{config.name!r}: {str(err).splitlines()[0]}') from None  # fmt: skip
    return model


def train(
    data_dir: str | Path,
    run_dir: str | Path,
    model_config: ModelConfig | None = None,
    config: TrainConfig | None = None,
    *,
    train_split: str | None = None,
    val_split: str | None = None,
    resume: bool = False,
    init_from: str | Path | None = None,
    device: str = 'auto',
    grid_cache: str | Path | None = None,
    stop_at: int | None = None,
    max_minutes: float | None = None,
    progress: bool = True,
    log: Any = None,
) -> TrainResult:
    """Train a detector on a KITTI-format data set.

    Args:
        data_dir: a KITTI root (holding training/ and ImageSets/) or a split folder.
        run_dir: where checkpoints and logs go.
        model_config: the model (a preset); None: the checkpoint's or init file's, else
            'default'.
        config: the training settings (None: defaults; with ``resume``, the checkpoint's).
        train_split: frames to train on (an ImageSets name or file; default 'train' if
            ImageSets/train.txt exists, else every frame).
        val_split: frames to validate on (default 'val' if listed, else no validation).
        resume: continue RUN_DIR/checkpoints/last.pt exactly where it stopped.
        init_from: start from the weights of this model file or checkpoint (iteration 0,
            fresh optimiser).
        device: 'cpu', 'cuda' or 'auto' (under torchrun: this process's GPU).
        grid_cache: folder for the validation frames' grids (gridded once per setting).
        stop_at: stop (with a checkpoint) once this iteration is reached; the run can be
            resumed later.
        max_minutes: stop likewise once this much wall time has passed.
        progress: draw a progress bar (rank 0).
        log: where messages go (default stdout).

    Returns:
        TrainResult.
    """
    out = log or sys.stdout
    ctx = setup_distributed(device)
    run_dir = Path(run_dir)
    ckpt_dir = run_dir / 'checkpoints'
    last_path = ckpt_dir / 'last.pt'
    resume_content = None
    if not resume and last_path.is_file():
        raise DataError(f'{last_path} exists: continue that run with --resume, or train into '
                        f'another --out')  # fmt: skip
    if max_minutes is not None and not max_minutes > 0:
        raise ConfigError(f'--max-minutes must be > 0, got {max_minutes}')
    if resume:
        if not last_path.is_file():
            raise DataError(f'--resume: {last_path} does not exist')
        resume_content = read_checkpoint(last_path)
        if resume_content.get('kind') != CHECKPOINT_KIND:
            raise ModelError(f'{last_path} is a model file, not a training checkpoint')
        stored = TrainConfig.from_dict(resume_content['train_config'])
        config = stored if config is None else config
    config = config or TrainConfig()
    if init_from is not None and resume:
        raise ConfigError('--resume and --init-from exclude each other')
    # Same weights on every process: seed before building the model.
    torch.manual_seed(config.seed)
    model, source = _resolve_model(
        model_config, None if init_from is None else Path(init_from), resume_content, ctx.device
    )
    model.train()
    mconf = model.config
    if config.lr is None:
        # Stored resolved, so a resumed run keeps the rate it started with.
        lr = PAPER_LR_FINE_TUNE if init_from is not None else PAPER_LR_FROM_SCRATCH
        config = replace(config, lr=lr)
    base_lr = float(config.lr)  # type: ignore[arg-type]
    schedule = StepSchedule(base_lr, config.iters, config.warmup_iters)

    split_dir = resolve_split_dir(data_dir)
    train_ids = split_frames(split_dir, train_split, 'train')
    if not train_ids:
        raise DataError(f'{split_dir}: no training frames')
    val_ids = split_frames(split_dir, val_split, 'val')
    if resume_content is not None:
        stored_digest = resume_content.get('train_frames')
        if stored_digest is not None and stored_digest != _digest(train_ids):
            raise DataError(f'--resume: the training frames of {split_dir} are not the ones '
                            f'the run started with')  # fmt: skip

    iteration = 0
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.SGD(
        params, lr=schedule.lr(0), momentum=config.momentum, weight_decay=config.weight_decay
    )
    if resume_content is not None:
        iteration = int(resume_content['iteration'])
        optimizer.load_state_dict(resume_content['optimizer'])

    net: nn.Module = model
    if ctx.distributed:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(
            model, device_ids=[ctx.device.index] if ctx.device.type == 'cuda' else None
        )

    dataset = DetectionDataset(
        split_dir, train_ids, spec=mconf.grid, features=model.feature_set,
        class_names=mconf.class_names, augment=config.augment, seed=config.seed,
        sensor_height=config.sensor_height, max_rotation_deg=config.max_rotation_deg,
    )  # fmt: skip
    sampler = StepSampler(len(train_ids), config.batch_size, config.seed, iteration,
                          config.iters, ctx.rank, ctx.world_size)  # fmt: skip
    loader = _loader(dataset, sampler, config, config.seed + ctx.rank, ctx.device.type == 'cuda')
    val_set = None
    if val_ids:
        val_set = GridFrameDataset(
            split_dir, val_ids[ctx.rank :: ctx.world_size], spec=mconf.grid,
            features=model.feature_set, cache_dir=grid_cache,
            sensor_height=config.sensor_height,
        )  # fmt: skip

    autocast = _autocast_dtype(config.precision, ctx.device)
    train_log = val_log = None
    if ctx.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        resume_at = iteration if resume_content is not None else None
        train_log = CsvLog(run_dir / 'train_log.csv',
                           ['iteration', 'lr', *LOSS_TERMS, 'it_per_s', 'elapsed_s'],
                           resume_at)  # fmt: skip
        val_log = CsvLog(run_dir / 'val_log.csv', val_columns(mconf.class_names), resume_at)
        about = {'model': mconf.to_dict(), 'train': config.to_dict(), 'data': str(split_dir),
                 'train_frames': len(train_ids), 'val_frames': len(val_ids),
                 'world_size': ctx.world_size}  # fmt: skip
        (run_dir / 'config.json').write_text(json.dumps(about, indent=2) + '\n')
        print(f'train {mconf.name!r} ({source}) on {len(train_ids)} frames of {split_dir}, '
              f'{len(val_ids)} for validation; {ctx.world_size} process(es) x batch '
              f'{config.batch_size} on {ctx.device}, '
              f'{"bf16 autocast" if autocast else "fp32"}, lr {base_lr:g} (x0.1 at '
              f'{schedule.milestones[0]} and {schedule.milestones[1]}), '
              f'from iteration {iteration} to {config.iters}', file=out, flush=True)  # fmt: skip

    if resume_content is not None:
        states = resume_content.get('rng') or []
        if len(states) == ctx.world_size:
            _set_rng_state(states[ctx.rank], ctx.device)
        elif ctx.main:
            print(f'note: the checkpoint holds RNG states of {len(states)} process(es), this '
                  f'run has {ctx.world_size}; the samplers are reseeded', file=out)  # fmt: skip
    if resume_content is None or len(resume_content.get('rng') or []) != ctx.world_size:
        torch.manual_seed(config.seed * 1000 + ctx.rank + iteration)

    content_extra = {'train_frames': _digest(train_ids)}
    trainer = Trainer(ctx, model, net, optimizer, schedule, config, autocast, mconf, out)
    final = config.iters if stop_at is None else min(stop_at, config.iters)
    validation: list[dict[str, Any]] = []
    last_saved: Path | None = None
    from topnet_ros.commands.progress import Progress

    bar = Progress(final - iteration, 'it', desc='train', enabled=progress and ctx.main)
    window: list[torch.Tensor] = []
    window_start = time.monotonic()
    start_time = time.monotonic()
    deadline = None if max_minutes is None else start_time + 60.0 * max_minutes
    try:
        batches = iter(loader)
        while iteration < final:
            images, boxes, _ = next(batches)
            terms = trainer.step(iteration, images, boxes)
            iteration += 1
            window.append(terms)
            if deadline is not None and _time_up(deadline, ctx, iteration, config.log_every):
                final = iteration  # out of time: stop here, with a checkpoint and an export
            if iteration % config.log_every == 0 or iteration == final:
                means = torch.stack(window).mean(0).tolist()
                now = time.monotonic()
                rate = len(window) / max(now - window_start, 1e-9)
                window, window_start = [], now
                values = dict(zip(LOSS_TERMS, means, strict=True))
                if train_log is not None:
                    train_log.write({'iteration': iteration, 'lr': schedule.lr(iteration - 1),
                                     **values, 'it_per_s': rate,
                                     'elapsed_s': now - start_time})  # fmt: skip
                bar.fields.update({_SHORT[k]: f'{v:.3f}' for k, v in values.items()})
                bar.fields['lr'] = f'{schedule.lr(iteration - 1):.3g}'
            bar.update(1)
            validate_now = val_set is not None and (
                (config.val_every and iteration % config.val_every == 0)
                or iteration == config.iters
            )
            if validate_now and val_set is not None:
                row = trainer.validate(val_set, iteration)
                if row is not None and val_log is not None:
                    val_log.write(row)
                    validation.append(row)
            if iteration % config.checkpoint_every == 0 or iteration == final:
                keep = iteration % config.checkpoint_every == 0
                last_saved = trainer.save(ckpt_dir, iteration, keep, content_extra)
    except KeyboardInterrupt:
        # One process only: under torchrun the others may not be there to gather RNG states.
        if iteration > 0 and not ctx.distributed:
            trainer.save(ckpt_dir, iteration, False, content_extra)
            if ctx.main:
                print(f'\ninterrupted at iteration {iteration}: wrote {last_path} '
                      f'(continue with --resume)', file=out)  # fmt: skip
        raise
    finally:
        bar.close()
    exported = None
    if ctx.main and iteration > 0:
        # The export always holds the latest weights: a run cut into chunks (--stop-at,
        # --max-minutes) ships, or starts the next run (--init-from), from any chunk.
        finished = iteration >= config.iters
        metadata = {
            'iterations': iteration, 'finished': finished, 'data': str(split_dir),
            'train_frames': len(train_ids), 'source': source,
        }  # fmt: skip
        tuned = trainer.tuned_thresholds
        if tuned is not None and tuned[0] == iteration and tuned[2]:
            metadata['score_thresholds'] = tuned[2]
            metadata['score_thresholds_from'] = (
                f'best F1 (moderate) on {tuned[1]} validation frames at iteration {iteration}'
            )
        exported = save_model(run_dir / 'model.pt', model, metadata)
        if finished:
            print(f'done: {iteration} iterations; wrote {last_path} and {exported}', file=out)
        else:
            print(f'stopped at iteration {iteration} of {config.iters}: wrote {last_path} '
                  f'(continue with --resume) and {exported}', file=out)  # fmt: skip
    return TrainResult(model, iteration, run_dir, last_saved, exported, validation)


def _time_up(deadline: float, ctx: DistContext, iteration: int, every: int) -> bool:
    """Whether the wall-time budget is spent; under torchrun every process agrees (rank 0's
    clock decides, checked every ``every`` iterations)."""
    if not ctx.distributed:
        return time.monotonic() > deadline
    if iteration % every:
        return False
    import torch.distributed as dist

    flag = torch.tensor([float(time.monotonic() > deadline and ctx.main)], device=ctx.device)
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return bool(flag.item())


class Trainer:
    """One step, one validation, one checkpoint of a run (the loop lives in train())."""

    def __init__(
        self,
        ctx: DistContext,
        model: TopNetDetector,
        net: nn.Module,
        optimizer: torch.optim.Optimizer,
        schedule: StepSchedule,
        config: TrainConfig,
        autocast: torch.dtype | None,
        mconf: ModelConfig,
        out: Any,
    ) -> None:
        self.ctx, self.model, self.net, self.optimizer = ctx, model, net, optimizer
        self.schedule, self.config, self.autocast, self.mconf = schedule, config, autocast, mconf
        self.out = out
        self.skipped = 0
        # (iteration, frames, class -> threshold) of the latest validation.
        self.tuned_thresholds: tuple[int, int, dict[str, float]] | None = None

    def step(self, iteration: int, images: torch.Tensor, boxes: Sequence[Any]) -> torch.Tensor:
        """One optimiser step; returns the (7,) detached loss terms (LOSS_TERMS order)."""
        device = self.ctx.device
        images = images.to(device, non_blocking=True)
        targets = _to_targets(boxes, self.mconf.num_classes, device)
        lr = self.schedule.lr(iteration)
        for group in self.optimizer.param_groups:
            group['lr'] = lr
        # The loss inside autocast too: autocast computes the loss functions in float32
        # whatever the dtype of the predictions.
        with torch.autocast(device.type, dtype=self.autocast or torch.bfloat16,
                            enabled=self.autocast is not None):  # fmt: skip
            output = self.net(images, targets)
            losses: DetectorLosses = self.model.loss(output, targets)
        self.optimizer.zero_grad(set_to_none=True)
        losses.total.backward()
        if self.config.clip_grad_norm > 0:
            nn.utils.clip_grad_norm_(self.model.parameters(), self.config.clip_grad_norm)
        terms = torch.stack([getattr(losses, k).detach().float() for k in LOSS_TERMS])
        # A non-finite loss would wreck the weights: skip that step (every process alike,
        # since DDP averaged the same gradients), and give up if it keeps happening.
        if bool(torch.isfinite(terms).all()):
            self.optimizer.step()
            self.skipped = 0
        else:
            self.skipped += 1
            if self.ctx.main:
                print(f'\nwarning: non-finite loss at iteration {iteration + 1}; step skipped',
                      file=self.out)  # fmt: skip
            if self.skipped >= 10:
                raise TopnetError(f'train: 10 non-finite losses in a row at iteration '
                                  f'{iteration + 1}; lower --lr')  # fmt: skip
        return terms.cpu()

    def validate(self, val_set: GridFrameDataset, iteration: int) -> dict[str, Any] | None:
        """KITTI BEV AP of the model on the validation frames (rank 0 gets the row)."""
        from topnet_ros.commands.predict import detect_frames, frame_loader
        from topnet_ros.evaluate import DIFFICULTIES, KITTI_CLASSES, evaluate
        from topnet_ros.pipeline import Pipeline

        precision = 'bf16' if self.autocast is not None else 'fp32'
        pipeline = Pipeline(self.model, self.mconf, self.ctx.device,
                            feature_set=self.model.feature_set, precision=precision,
                            sensor_height=self.config.sensor_height)  # fmt: skip
        try:
            pairs = [(frame.objects, det) for frame, det in detect_frames(
                pipeline, frame_loader(val_set, self.config.workers))]  # fmt: skip
        finally:
            self.model.train()
        if self.ctx.distributed:
            import torch.distributed as dist

            gathered: list[Any] = [None] * self.ctx.world_size
            dist.all_gather_object(gathered, pairs)
            pairs = [p for part in gathered for p in part]
        if not self.ctx.main:
            return None
        scored = [c for c in KITTI_CLASSES if c in self.mconf.class_names]
        if not scored:
            return None
        result = evaluate([list(g) for g, _ in pairs], [d for _, d in pairs], scored)
        row: dict[str, Any] = {'iteration': iteration}
        for cls, r in result.classes.items():
            for metric in ('ap11', 'ap40'):
                for d, name in enumerate(DIFFICULTIES):
                    row[f'{cls}_{metric}_{name}'] = float(getattr(r, metric)[d])
        # The node's default per-class thresholds (Pipeline tuned_thresholds) come from the
        # final validation: the best F1 at moderate difficulty.
        self.tuned_thresholds = (iteration, len(pairs), result.f1_thresholds())
        summary = ', '.join(f'{c} {row[f"{c}_ap11_moderate"]:.1f}' for c in scored)
        print(f'\nvalidation at {iteration} ({len(pairs)} frames): BEV AP11 moderate {summary}',
              file=self.out, flush=True)  # fmt: skip
        return row

    def save(self, ckpt_dir: Path, iteration: int, keep: bool, extra: Mapping[str, Any]) -> Path:
        """Write last.pt (and iter_N.pt when ``keep``); every process's RNG state goes in."""
        states = [_rng_state(self.ctx.device)]
        if self.ctx.distributed:
            import torch.distributed as dist

            gathered: list[Any] = [None] * self.ctx.world_size
            dist.all_gather_object(gathered, {k: v.cpu() for k, v in states[0].items()})
            states = gathered
        last = ckpt_dir / 'last.pt'
        if not self.ctx.main:
            return last
        content = model_file_dict(self.model, {'iterations': iteration})
        content.update({
            'kind': CHECKPOINT_KIND,
            'iteration': iteration,
            'optimizer': self.optimizer.state_dict(),
            'scheduler': self.schedule.state_dict(),
            'train_config': self.config.to_dict(),
            'rng': states,
            'world_size': self.ctx.world_size,
            **extra,
        })  # fmt: skip
        save_checkpoint(last, content)
        if keep:
            save_checkpoint(ckpt_dir / f'iter_{iteration:07d}.pt', content)
        return last


# ---------------------------------------------------------------------------------------------
# topnet train


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``topnet train`` (None defaults: take the checkpoint's value on --resume)."""
    d = TrainConfig()
    parser.add_argument(
        '--data',
        metavar='KITTI_DIR',
        type=Path,
        required=True,
        help='KITTI root (training/, ImageSets/) or a split folder',
    )
    parser.add_argument(
        '--out',
        metavar='RUN_DIR',
        type=Path,
        required=True,
        help='run folder: checkpoints/, logs, model.pt',
    )
    parser.add_argument(
        '--preset',
        help="model preset: net1..net8 or 'default' (default: "
        "'default', or the model of --init-from / --resume)",
    )
    parser.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='FIELD=VALUE',
        help='a DetectorConfig field of the preset, e.g. roi_batch_size=128 (repeatable; '
        'needs --preset)',
    )
    parser.add_argument('--iters', type=int, help=f'iterations ({d.iters})')
    parser.add_argument('--batch', type=int, help=f'frames per step and process ({d.batch_size})')
    parser.add_argument(
        '--lr',
        type=float,
        help=f'base learning rate ({PAPER_LR_FROM_SCRATCH:g};'
        f' {PAPER_LR_FINE_TUNE:g} with --init-from)',
    )
    parser.add_argument('--warmup', type=int, help='linear warm-up iterations (0)')
    parser.add_argument('--weight-decay', type=float, help=f'L2 weight decay ({d.weight_decay})')
    parser.add_argument(
        '--clip-grad', type=float, help=f'gradient norm clip, 0 = off ({d.clip_grad_norm})'
    )
    parser.add_argument(
        '--seed', type=int, help=f'seed of weights, order, augmentation ({d.seed})'
    )
    parser.add_argument('--no-augment', action='store_true', help='no flip / rotation')
    parser.add_argument(
        '--val-every',
        type=int,
        help=f'validate every K iterations, 0 = at the end ({d.val_every})',
    )
    parser.add_argument(
        '--checkpoint-every',
        type=int,
        help=f'checkpoint every K iterations ({d.checkpoint_every})',
    )
    parser.add_argument(
        '--log-every', type=int, help=f'CSV row every K iterations ({d.log_every})'
    )
    parser.add_argument(
        '--workers', type=int, help=f'data loading processes per training process ({d.workers})'
    )
    parser.add_argument(
        '--precision',
        choices=PRECISIONS,
        help='auto: bf16 autocast where the hardware has bf16 (default)',
    )
    parser.add_argument(
        '--split',
        metavar='NAME|FILE',
        help='training frames (default ImageSets/train.txt, else every frame)',
    )
    parser.add_argument('--val-split', metavar='NAME|FILE',
                        help="validation frames (default ImageSets/val.txt if there; 'none' "
                             'for no validation)')  # fmt: skip
    parser.add_argument(
        '--grid-cache',
        metavar='DIR',
        type=Path,
        help='keep the validation grids here between validations and runs',
    )
    parser.add_argument('--resume', action='store_true', help='continue RUN_DIR exactly')
    parser.add_argument(
        '--init-from',
        metavar='CKPT',
        type=Path,
        help='start from these weights (model file or checkpoint)',
    )
    parser.add_argument(
        '--stop-at',
        type=int,
        metavar='ITER',
        help='stop with a checkpoint at this iteration (resume later)',
    )
    parser.add_argument('--max-minutes', type=float, metavar='MIN',
                        help='stop with a checkpoint after this much wall time')  # fmt: skip
    parser.add_argument('--device', default='auto', help='cpu, cuda or auto (default)')
    parser.add_argument(
        '--threads', type=int, default=1, help='torch threads per training process (1)'
    )
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


_FLAG_FIELDS = {'iters': 'iters', 'batch': 'batch_size', 'lr': 'lr', 'warmup': 'warmup_iters',
                'weight_decay': 'weight_decay', 'clip_grad': 'clip_grad_norm', 'seed': 'seed',
                'val_every': 'val_every', 'checkpoint_every': 'checkpoint_every',
                'log_every': 'log_every', 'workers': 'workers',
                'precision': 'precision'}  # fmt: skip


def config_from_args(args: argparse.Namespace, base: TrainConfig | None = None) -> TrainConfig:
    """A TrainConfig: ``base`` (or the defaults) with the flags that were given."""
    changes = {
        f: getattr(args, a) for a, f in _FLAG_FIELDS.items() if getattr(args, a) is not None
    }
    if args.no_augment:
        changes['augment'] = False
    return replace(base or TrainConfig(), **changes)


def run(args: argparse.Namespace) -> int:
    """``topnet train``."""
    if args.threads < 1:
        raise ConfigError(f'--threads must be >= 1, got {args.threads}')
    torch.set_num_threads(args.threads)
    base = None
    if args.resume:
        last = args.out / 'checkpoints' / 'last.pt'
        stored = read_checkpoint(last).get('train_config')  # none in a model file: train()
        base = None if stored is None else TrainConfig.from_dict(stored)  # refuses it
    config = config_from_args(args, base)
    model_config = model_preset(args.preset) if args.preset else None
    if args.set:
        if model_config is None:
            raise ConfigError('--set changes a preset: give --preset as well')
        model_config = with_detector_settings(model_config, args.set)
    result = train(
        args.data, args.out, model_config, config, train_split=args.split,
        val_split=args.val_split, resume=args.resume, init_from=args.init_from,
        device=args.device, grid_cache=args.grid_cache, stop_at=args.stop_at,
        max_minutes=args.max_minutes,
        progress=not args.no_progress,
    )  # fmt: skip
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    del result
    return 0
