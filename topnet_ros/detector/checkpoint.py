"""Model files: weights plus everything needed to use them, loaded as data only.

A model file is a ``torch.save`` of a plain dict (loaded with ``weights_only=True``, never
pickled code)::

    {'format': 'topnet_ros.model', 'version': 1,
     'model_config': ModelConfig.to_dict(),   # grid spec, feature set name, detector, classes
     'feature_set': FeatureSet.to_dict(),     # layers and normalisation constants, verbatim
     'state_dict': {name: tensor},
     'metadata': {str: plain values}}         # optional: what it was trained on, for how long

The file, not the code, is the authority for grid, features, normalisation and classes: a
model trained with some normalisation constant keeps it even if FEATURE_SETS changes later.

A training checkpoint is the same dict with more keys (optimiser, scheduler, RNG states,
iteration, ...): ``load_model`` reads either, and ``topnet export`` strips a training
checkpoint down to a model file for shipping.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from topnet_ros.config import FeatureSet, ModelConfig
from topnet_ros.detector.model import TopNetDetector
from topnet_ros.errors import ConfigError, ModelError

FORMAT = 'topnet_ros.model'
VERSION = 1
MODEL_KEYS = ('format', 'version', 'model_config', 'feature_set', 'state_dict', 'metadata')


@dataclass(frozen=True)
class LoadedModel:
    """A model read from a file, with its configuration.

    Attributes:
        model: the detector, in eval mode, on the requested device.
        config: its ModelConfig.
        feature_set: the feature set (normalisation) it was trained with, from the file.
        metadata: plain values stored with it.
        path: the file it came from.
    """

    model: TopNetDetector
    config: ModelConfig
    feature_set: FeatureSet
    metadata: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None


def model_file_dict(
    model: TopNetDetector, metadata: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """The model-file dict of ``model`` (weights on the CPU); a training checkpoint adds keys."""
    return {
        'format': FORMAT,
        'version': VERSION,
        'model_config': model.config.to_dict(),
        'feature_set': model.feature_set.to_dict(),
        'state_dict': {k: v.detach().cpu() for k, v in model.state_dict().items()},
        'metadata': dict(metadata or {}),
    }


def save_checkpoint(path: str | Path, content: Mapping[str, Any]) -> Path:
    """Write a checkpoint dict atomically (a temporary file renamed into place)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + '.', suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'wb') as f:
            torch.save(dict(content), f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_model(
    path: str | Path, model: TopNetDetector, metadata: Mapping[str, Any] | None = None
) -> Path:
    """Write ``model`` as a model file (weights and configuration only)."""
    return save_checkpoint(path, model_file_dict(model, metadata))


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The dict of a model file or training checkpoint, tensors on the CPU.

    Raises:
        ModelError: missing, unreadable or not a topnet_ros model file (names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f'model file {path} does not exist')
    try:
        content = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as err:  # torch raises many kinds for a corrupt or foreign file
        raise ModelError(f'model file {path} cannot be read as a weights-only torch file: '
                         f'{type(err).__name__}: {err}') from None  # fmt: skip
    return check_content(content, path)


def check_content(
    content: Any,
    path: str | Path,
    required: tuple[str, ...] = ('model_config', 'feature_set', 'state_dict'),
) -> dict[str, Any]:
    """``content`` if it is a model-file dict of this code's version holding ``required``.

    The one check of a file's tags, shared by .pt files and the metadata of .onnx files.

    Raises:
        ModelError: no format tag, another version, or a missing key (names the file).
    """
    if not isinstance(content, dict) or content.get('format') != FORMAT:
        raise ModelError(f'model file {path} is not a {FORMAT} file (no format tag)')
    if content.get('version') != VERSION:
        raise ModelError(f'model file {path} has format version {content.get("version")}; '
                         f'this code reads version {VERSION}')  # fmt: skip
    missing = [k for k in required if k not in content]
    if missing:
        raise ModelError(f'model file {path} lacks {missing}')
    return content


def weights_of(content: Mapping[str, Any]) -> dict[str, Any]:
    """The state dict of a checkpoint dict, without the 'module.' that DistributedDataParallel
    puts before every name."""
    state = dict(content['state_dict'])
    prefix = 'module.'
    if state and all(k.startswith(prefix) for k in state):
        return {k[len(prefix) :]: v for k, v in state.items()}
    return state


def detector_of(content: Mapping[str, Any], source: str = '<dict>') -> TopNetDetector:
    """The (untrained) detector a checkpoint dict's configuration and feature set describe.

    Raises:
        ModelError: a configuration that does not parse, a feature set that is not the
            configuration's, or parts not implemented (names ``source``).
    """
    try:
        config = ModelConfig.from_dict(dict(content['model_config']))
        features = FeatureSet.from_dict(dict(content['feature_set']))
    except (ConfigError, TypeError, ValueError) as err:
        raise ModelError(f'model file {source}: bad configuration: {err}') from None
    if features.name != config.features:
        raise ModelError(f'model file {source}: feature set {features.name!r} does not match '
                         f'the configuration ({config.features!r})')  # fmt: skip
    try:
        return TopNetDetector(config, feature_set=features)
    except ConfigError as err:
        raise ModelError(f'model file {source}: {err}') from None


def model_from_checkpoint(
    content: Mapping[str, Any], device: torch.device | str = 'cpu', source: str = '<dict>'
) -> LoadedModel:
    """Build the detector of a checkpoint dict (see read_checkpoint) and load its weights."""
    model = detector_of(content, source)
    config, features = model.config, model.feature_set
    result = model.load_state_dict(weights_of(content), strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ModelError(f'model file {source}: weights do not fit the {config.name!r} model '
                         f'(missing {result.missing_keys[:5]}, unexpected '
                         f'{result.unexpected_keys[:5]})')  # fmt: skip
    metadata = dict(content.get('metadata') or {})
    model.to(device).eval()
    return LoadedModel(model, config, features, metadata, Path(source))


def load_model(path: str | Path, device: torch.device | str = 'cpu') -> LoadedModel:
    """Read a model file or training checkpoint into an eval-mode detector on ``device``.

    Raises:
        ModelError: the file is missing, corrupt, foreign, or its weights do not fit its
            configuration (the message names the file).
    """
    try:
        return model_from_checkpoint(read_checkpoint(path), device, str(path))
    except RuntimeError as err:  # size mismatches from load_state_dict
        raise ModelError(
            f'model file {path}: weights do not fit its configuration: {err}'
        ) from None


def export_checkpoint(
    source: str | Path, destination: str | Path, metadata: Mapping[str, Any] | None = None
) -> Path:
    """Strip a training checkpoint to a model file (weights, configuration, metadata).

    The model is rebuilt and its weights loaded first, so a file that would not load is
    never written.
    """
    content = read_checkpoint(source)
    model_from_checkpoint(content, 'cpu', str(source))
    out = {k: content[k] for k in MODEL_KEYS if k in content}
    out['metadata'] = {**dict(content.get('metadata') or {}), **dict(metadata or {})}
    out['state_dict'] = weights_of(content)
    return save_checkpoint(destination, out)
