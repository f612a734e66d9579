"""`topnet simulate --class-frequency`: a training set may boost rare classes."""

from __future__ import annotations

import argparse

import pytest

from topnet_ros.commands.simulate import config_with_class_frequency, parse_class_frequency
from topnet_ros.data.sim.scene import TABLE_I_FREQUENCY


def test_parse_and_apply() -> None:
    changes = parse_class_frequency('Pedestrian=25, Cyclist=15')
    assert changes == {'Pedestrian': 25.0, 'Cyclist': 15.0}
    config = config_with_class_frequency(changes)
    assert config is not None  # some frequencies changed
    frequency = config.scene.class_frequency
    assert frequency['Pedestrian'] == 25.0 and frequency['Cyclist'] == 15.0
    assert frequency['Car'] == TABLE_I_FREQUENCY['Car']  # the others as in Table I
    assert config_with_class_frequency(None) is None


@pytest.mark.parametrize('text', ['Bus=3', 'Car', 'Car=lots', 'Car=-1'])
def test_bad_frequencies_name_the_item(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError, match=text.split('=')[0]):
        parse_class_frequency(text)
