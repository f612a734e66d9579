"""Model files: round trips, export of training checkpoints, refusal of bad files."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from topnet_ros.commands import cli
from topnet_ros.config import FeatureSet, GridSpec, ModelConfig, model_preset
from topnet_ros.detector.checkpoint import (
    MODEL_KEYS,
    export_checkpoint,
    load_model,
    model_file_dict,
    read_checkpoint,
    save_checkpoint,
    save_model,
)
from topnet_ros.detector.model import TopNetDetector
from topnet_ros.errors import ModelError


def tiny_config(classes: tuple[str, ...] = ('Car', 'Pedestrian', 'Cyclist')) -> ModelConfig:
    det = dataclasses.replace(
        model_preset('default').detector, light_widths=(4, 8, 8, 16), light_channels=16,
        rpn_channels=16, light_head_channels=8, light_head_hidden=32,
    )  # fmt: skip
    return ModelConfig('tiny', GridSpec((0.0, 12.0), (-6.0, 6.0), 0.15), 'F1', det, classes)


def outputs(model: TopNetDetector) -> torch.Tensor:
    torch.manual_seed(5)
    x = torch.rand(1, 5, 80, 80)
    with torch.no_grad():
        return model.eval()(x).roi.cls_logits


def test_model_file_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = TopNetDetector(tiny_config())
    path = save_model(tmp_path / 'm.pt', model, {'iterations': 12, 'data': 'sim seed 3'})
    loaded = load_model(path)
    assert loaded.config == model.config
    assert loaded.feature_set == model.feature_set
    assert loaded.metadata == {'iterations': 12, 'data': 'sim seed 3'}
    assert not loaded.model.training
    torch.testing.assert_close(outputs(loaded.model), outputs(model), rtol=0, atol=0)


# The paper's other meta-architecture and extractors, small (an 80 x 80 grid: 5 x 5 at stride 16).
PAPER_PARTS: dict[str, dict[str, object]] = {
    'rfcn': dict(
        meta_architecture='rfcn',
        backbone='resnet18',
        feature_stride=16,
        box_head='resnet_conv5',
        crop_size=18,
        rfcn_depth=16,
    ),
    'inception_v2': dict(
        backbone='inception_v2',
        feature_stride=16,
        box_head='inception_v2_mixed5',
        inception_depth_multiplier=0.25,
    ),
}


@pytest.mark.parametrize('architecture', sorted(PAPER_PARTS))
def test_paper_architectures_round_trip(tmp_path: Path, architecture: str) -> None:
    torch.manual_seed(0)
    base = tiny_config()
    config = dataclasses.replace(
        base,
        name=architecture,
        detector=dataclasses.replace(base.detector, **PAPER_PARTS[architecture]),
    )
    model = TopNetDetector(config)
    path = save_model(tmp_path / 'm.pt', model, {'iterations': 1})
    loaded = load_model(path)
    assert loaded.config == config and type(loaded.model.roi_heads) is type(model.roi_heads)
    torch.testing.assert_close(outputs(loaded.model), outputs(model), rtol=0, atol=0)
    dets = loaded.model.postprocess(loaded.model(torch.rand(1, 5, 80, 80)), (0.0, 0.0, 0.0))
    assert len(dets[0]) > 0


def test_file_normalisation_is_the_authority(tmp_path: Path) -> None:
    model = TopNetDetector(tiny_config())
    content = model_file_dict(model)
    content['feature_set'] = {**content['feature_set'], 'detections_max': 32.0}
    path = save_checkpoint(tmp_path / 'm.pt', content)
    loaded = load_model(path)
    assert loaded.feature_set.detections_max == 32.0
    assert loaded.model.feature_set == loaded.feature_set


def test_export_strips_a_training_checkpoint(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = TopNetDetector(tiny_config())
    optimiser = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
    training = {
        **model_file_dict(model),
        'optimizer': optimiser.state_dict(),
        'iteration': 400,
        'rng': torch.get_rng_state(),
    }
    # As DistributedDataParallel saves it.
    training['state_dict'] = {f'module.{k}': v for k, v in training['state_dict'].items()}
    src = save_checkpoint(tmp_path / 'last.pt', training)
    assert torch.equal(outputs(load_model(src).model), outputs(model))
    out = export_checkpoint(src, tmp_path / 'model.pt', {'note': 'chunk 1'})
    content = read_checkpoint(out)
    assert set(content) <= set(MODEL_KEYS)
    assert content['metadata'] == {'note': 'chunk 1'}
    assert not any(k.startswith('module.') for k in content['state_dict'])
    torch.testing.assert_close(outputs(load_model(out).model), outputs(model), rtol=0, atol=0)


def test_topnet_export_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = TopNetDetector(tiny_config())
    src = save_checkpoint(tmp_path / 'last.pt', {**model_file_dict(model), 'iteration': 3})
    dst = tmp_path / 'shipped.pt'
    assert cli.main(['export', str(src), str(dst), '--note', 'x']) == 0
    assert 'tiny' in capsys.readouterr().out
    assert read_checkpoint(dst)['metadata'] == {'note': 'x'}


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match='nothere.pt'):
        load_model(tmp_path / 'nothere.pt')


def test_corrupt_file_is_named(tmp_path: Path) -> None:
    path = tmp_path / 'broken.pt'
    path.write_bytes(b'PK\x03\x04 this is not a torch file' * 10)
    with pytest.raises(ModelError, match='broken.pt'):
        load_model(path)
    # A truncated real model file.
    good = save_model(tmp_path / 'good.pt', TopNetDetector(tiny_config()))
    cut = tmp_path / 'cut.pt'
    cut.write_bytes(good.read_bytes()[:2000])
    with pytest.raises(ModelError, match='cut.pt'):
        load_model(cut)


class Payload:
    """An arbitrary object: a weights-only load must refuse to rebuild it."""

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (print, ('code ran',))


def test_pickled_code_is_refused(tmp_path: Path) -> None:
    model = TopNetDetector(tiny_config())
    content = {**model_file_dict(model), 'extra': Payload()}
    path = tmp_path / 'evil.pt'
    with path.open('wb') as f:
        torch.save(content, f)
    with pytest.raises(ModelError, match='evil.pt'):
        load_model(path)


def test_foreign_and_mismatched_files(tmp_path: Path) -> None:
    foreign = tmp_path / 'foreign.pt'
    torch.save({'weights': torch.zeros(3)}, foreign)
    with pytest.raises(ModelError, match='foreign.pt.*format'):
        load_model(foreign)
    # Weights of a 6-class model under a 3-class configuration.
    six = model_file_dict(TopNetDetector(tiny_config(('A', 'B', 'C', 'D', 'E', 'F'))))
    three = model_file_dict(TopNetDetector(tiny_config()))
    path = save_checkpoint(tmp_path / 'mixed.pt', {**three, 'state_dict': six['state_dict']})
    with pytest.raises(ModelError, match='mixed.pt'):
        load_model(path)
    # A feature set that is not the configured one.
    other = {**three, 'feature_set': FeatureSet('F2', ('intensity',)).to_dict()}
    path = save_checkpoint(tmp_path / 'features.pt', other)
    with pytest.raises(ModelError, match='features.pt'):
        load_model(path)
