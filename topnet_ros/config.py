"""Configuration as data: frozen dataclasses with the paper's defaults.

Everything here is saved inside every checkpoint, so a model file carries the grid spec and
features it was trained with. Nothing in this module imports torch, numba or ROS.
"""

from __future__ import annotations

import ast
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, TypeVar

from topnet_ros.errors import ConfigError
from topnet_ros.kitti_constants import KITTI_CLASSES

_T = TypeVar('_T')
# Relative tolerance when checking that an extent is a whole number of cells.
_CELL_TOLERANCE = 1e-6
# The most cells a grid may have: 4096 x 4096, 64 MB a float32 layer (the paper's grids have
# 400 x 400 and 600 x 600). A larger spec, as a model file or a flag may hold, is refused
# before any array is allocated.
MAX_GRID_CELLS = 4096 * 4096


@dataclass(frozen=True)
class GridSpec:
    """A top-view grid in the sensor frame (metres).

    Cell ``[i, j]`` holds ``x_min + i * cell_size <= x < x_min + (i + 1) * cell_size`` and
    ``y_min + j * cell_size <= y < ...``: rows run along +x (forward), columns along +y (left).
    The paper's grid is 60 m x 60 m in front of the sensor, sensor at the bottom centre.
    """

    x_range: tuple[float, float] = (0.0, 60.0)
    y_range: tuple[float, float] = (-30.0, 30.0)
    cell_size: float = 0.15

    def __post_init__(self) -> None:
        object.__setattr__(self, 'x_range', tuple(float(v) for v in self.x_range))
        object.__setattr__(self, 'y_range', tuple(float(v) for v in self.y_range))
        object.__setattr__(self, 'cell_size', float(self.cell_size))
        if len(self.x_range) != 2 or len(self.y_range) != 2:
            raise ConfigError('GridSpec: x_range and y_range must be (min, max) pairs')
        if not all(math.isfinite(v) for v in (*self.x_range, *self.y_range, self.cell_size)):
            raise ConfigError('GridSpec: ranges and cell_size must be finite')
        if self.cell_size <= 0:
            raise ConfigError(f'GridSpec: cell_size must be > 0 m, got {self.cell_size}')
        for name, (lo, hi) in (('x_range', self.x_range), ('y_range', self.y_range)):
            if hi <= lo:
                raise ConfigError(f'GridSpec: {name} must have max > min, got {(lo, hi)}')
            cells = (hi - lo) / self.cell_size
            if abs(cells - round(cells)) > _CELL_TOLERANCE * max(1.0, cells):
                raise ConfigError(
                    f'GridSpec: {name} extent {hi - lo} m is not a whole number of '
                    f'{self.cell_size} m cells'
                )
        if self.rows * self.cols > MAX_GRID_CELLS:
            raise ConfigError(
                f'GridSpec: {self.rows} x {self.cols} cells is more than the '
                f'{MAX_GRID_CELLS} a grid may have (4096 x 4096); use larger '
                'cells or a smaller area'
            )

    @classmethod
    def preset(cls, cell_size: float) -> GridSpec:
        """The paper's 60 m x 60 m grid at 0.15 m (400 x 400) or 0.10 m (600 x 600)."""
        return cls(cell_size=cell_size)

    @property
    def rows(self) -> int:
        """Number of cells along x."""
        return round((self.x_range[1] - self.x_range[0]) / self.cell_size)

    @property
    def cols(self) -> int:
        """Number of cells along y."""
        return round((self.y_range[1] - self.y_range[0]) / self.cell_size)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return (self.rows, self.cols)

    def to_dict(self) -> dict[str, Any]:
        """Plain types, for checkpoints and YAML."""
        return {
            'x_range': list(self.x_range),
            'y_range': list(self.y_range),
            'cell_size': self.cell_size,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GridSpec:
        """Inverse of to_dict; unknown keys are an error."""
        try:
            kwargs: dict[str, Any] = {
                k: tuple(v) if isinstance(v, list) else v for k, v in data.items()
            }
            return cls(**kwargs)
        except TypeError as err:
            raise ConfigError(f'GridSpec: bad fields {sorted(data)}: {err}') from None


# Every layer a GridMap holds (topnet_ros.grid), in the order renderers show them.
GRID_LAYERS: tuple[str, ...] = (
    'intensity',
    'z_min',
    'z_max',
    'detections',
    'observations',
    'path_length',
    'decay_rate',
)


@dataclass(frozen=True)
class FeatureSet:
    """Which grid layers a network sees (paper, Table 1), and how they become its input.

    ``layers`` are GridMap layer names in channel order. ``GridMap.to_tensor`` maps every
    layer to [0, 1] with the constants below, so a checkpoint that stores its FeatureSet
    normalises exactly as it was trained:

    - ``intensity``: ``clip(mean reflectance / intensity_max, 0, 1)``; empty cells 0. KITTI
      reflectance is already in [0, 1]; a 0-255 driver needs its cloud scaled first.
    - ``z_min``, ``z_max``: height above the nominal ground, ``h = z + sensor_height`` (m),
      mapped linearly from ``height_range_m`` to [0, 1] and clipped; empty cells 0 (so an
      empty cell reads "at or below the lowest height", as in the authors' 8-bit layers).
    - ``detections``, ``observations``: ``clip(log1p(n) / log1p(n_max), 0, 1)`` with
      ``detections_max`` / ``observations_max``: counts span four decades near the sensor.
    - ``path_length`` (no paper net uses it): ``clip(log1p(L / cell_size) /
      log1p(observations_max), 0, 1)``, L in cell widths reads like a ray count.
    - ``decay_rate`` (lambda, 1/m): ``1 - exp(-lambda * cell_size)``, the probability that a
      ray crossing one whole cell is reflected in it; 0 where no ray reached.

    ``remove_ground`` drops points less than ``ground_clearance_m`` above the fitted ground
    plane from the point layers (intensity, z, detections). ``ground_rays`` says whether those
    ground points still cast rays (observations, path_length): yes by default, because a ray
    that reaches the road is the evidence that the space above it is free.
    """

    name: str
    layers: tuple[str, ...]
    remove_ground: bool = False
    ground_rays: bool = True
    ground_clearance_m: float = 0.2
    intensity_max: float = 1.0
    height_range_m: tuple[float, float] = (-0.5, 2.5)
    detections_max: float = 64.0
    observations_max: float = 2048.0

    def __post_init__(self) -> None:
        object.__setattr__(self, 'layers', tuple(str(v) for v in self.layers))
        object.__setattr__(self, 'height_range_m', tuple(float(v) for v in self.height_range_m))
        for field in ('ground_clearance_m', 'intensity_max', 'detections_max', 'observations_max'):
            object.__setattr__(self, field, float(getattr(self, field)))
        if not self.name:
            raise ConfigError('FeatureSet: name must not be empty')
        if not self.layers:
            raise ConfigError(f'FeatureSet {self.name}: layers must not be empty')
        unknown = [v for v in self.layers if v not in GRID_LAYERS]
        if unknown:
            raise ConfigError(
                f'FeatureSet {self.name}: unknown layers {unknown}; known: {list(GRID_LAYERS)}'
            )
        if len(set(self.layers)) != len(self.layers):
            raise ConfigError(f'FeatureSet {self.name}: repeated layer in {list(self.layers)}')
        if len(self.height_range_m) != 2 or not all(map(math.isfinite, self.height_range_m)):
            raise ConfigError(f'FeatureSet {self.name}: height_range_m must be a finite pair')
        lo, hi = self.height_range_m
        if hi <= lo:
            raise ConfigError(f'FeatureSet {self.name}: height_range_m must have max > min')
        for field in ('intensity_max', 'detections_max', 'observations_max'):
            value = getattr(self, field)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f'FeatureSet {self.name}: {field} must be > 0, got {value}')
        if not math.isfinite(self.ground_clearance_m):
            raise ConfigError(f'FeatureSet {self.name}: ground_clearance_m must be finite')

    @property
    def channels(self) -> int:
        """Number of network input channels."""
        return len(self.layers)

    def to_dict(self) -> dict[str, Any]:
        """Plain types, for checkpoints and YAML."""
        return dataclass_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FeatureSet:
        """Inverse of to_dict; unknown keys are an error."""
        try:
            kwargs: dict[str, Any] = {
                k: tuple(v) if isinstance(v, list) else v for k, v in data.items()
            }
            return cls(**kwargs)
        except TypeError as err:
            raise ConfigError(f'FeatureSet: bad fields {sorted(data)}: {err}') from None


_F1_LAYERS = ('intensity', 'z_min', 'z_max', 'detections', 'observations')

# The paper's feature configurations (Table 1), by the names the paper gives them.
FEATURE_SETS: dict[str, FeatureSet] = {
    'F1': FeatureSet('F1', _F1_LAYERS),
    'F2': FeatureSet('F2', ('intensity', 'z_min', 'z_max', 'decay_rate')),
    'F3': FeatureSet('F3', ('intensity', 'detections', 'observations')),
    'F1*': FeatureSet('F1*', _F1_LAYERS, remove_ground=True),
}


def feature_set(name: str | FeatureSet) -> FeatureSet:
    """A FeatureSet by its paper name ('F1', 'F2', 'F3', 'F1*'; 'F1star' is 'F1*').

    A FeatureSet passes through unchanged; names are case-insensitive.
    """
    if isinstance(name, FeatureSet):
        return name
    if not isinstance(name, str):
        raise ConfigError(f'feature set must be a name or a FeatureSet, got {type(name).__name__}')
    key = name.strip().upper().replace('STAR', '*')
    if key not in FEATURE_SETS:
        raise ConfigError(
            f'unknown feature set {name!r}; known: {sorted(FEATURE_SETS)} (or F1star)'
        )
    return FEATURE_SETS[key]


def dataclass_to_dict(obj: Any) -> dict[str, Any]:
    """A frozen config dataclass as plain types (tuples become lists)."""

    def plain(value: Any) -> Any:
        if isinstance(value, tuple | list):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(asdict(obj))


# ---------------------------------------------------------------------------------------------
# The detector and the model (topnet_ros.detector): section 4 of the paper, with the TF Object
# Detection API's Faster R-CNN defaults where the paper is silent.

META_ARCHITECTURES = ('faster_rcnn', 'rfcn')
BACKBONES = ('resnet18', 'resnet50', 'resnet101', 'light', 'inception_v2')
BOX_HEADS = ('resnet_conv5', 'light', 'inception_v2_mixed5')
BOX_ENCODINGS = ('B1', 'B2', 'B3')
NMS_KINDS = ('rotated', 'axis_aligned')
NORM_KINDS = ('batch', 'frozen', 'group')
# Scale factors of the rotated codes (B1: the lab's [10, 10, 5, 5, 5, 5]; B2 and B3 by analogy:
# positions x10, log extents x5, angle x5).
ROTATED_CODE_WEIGHTS: dict[str, tuple[float, ...]] = {
    'B1': (10.0, 10.0, 5.0, 5.0, 5.0, 5.0),
    'B2': (10.0, 10.0, 5.0, 5.0, 5.0),
    'B3': (10.0, 10.0, 10.0, 10.0, 5.0),
}
# The paper trains one network on these (Van merged into Car, Person_sitting into Pedestrian).
PAPER_CLASSES = ('Car', 'Pedestrian', 'Cyclist', 'Truck', 'Misc', 'Tram')
# Prior box heights (m, KITTI label means) where a detection's cells hold no height.
CLASS_HEIGHTS_M: dict[str, float] = {
    'Car': 1.56,
    'Van': 2.21,
    'Truck': 3.25,
    'Pedestrian': 1.76,
    'Person_sitting': 1.27,
    'Cyclist': 1.74,
    'Tram': 3.53,
    'Misc': 1.91,
}
_DEFAULT_HEIGHT_M = 1.7
# The height check after NMS (postprocess.gate_heights), on what the grid measures in a box:
# its points' span from the lowest to the highest. A pedestrian or cyclist taller than
# CLASS_MAX_HEIGHTS_M is dropped: KITTI labels put them at 2.0 m at most (the 0.2 m margin
# covers a bottom read from ground points a little below the feet), and poles, sign posts
# and tree trunks, which look like a person from above, are taller. A detection whose points
# span less than CLASS_MIN_SPANS_M (or that holds none) is dropped too: a person seen at all
# spans a metre or more, even at 50 m (4 beams), and a car 30 cm (its roof behind another
# car), while what a net takes for either on the road spans a few centimetres. On 250 unseen
# simulated frames the checks remove 313 of the built-in model's 516 false pedestrians scoring
# 0.3 or more against 14 of 185 true ones (AP11 moderate 36.3 -> 43.3; cyclists 63.3 ->
# 65.9; cars unchanged), and on the three real KITTI frames 14 of its 19 false positives, no
# true one. Cars have no maximum: a tree above one would raise it.
CLASS_MAX_HEIGHTS_M: dict[str, float] = {'Pedestrian': 2.2, 'Person_sitting': 2.2, 'Cyclist': 2.2}
CLASS_MIN_SPANS_M: dict[str, float] = {'Car': 0.3, 'Van': 0.3, 'Pedestrian': 0.9, 'Cyclist': 0.9}


def _choice(owner: str, field_name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f'{owner}: {field_name} must be one of {list(allowed)}, got {value!r}')


def _training_only(default: _T) -> _T:
    """A DetectorConfig field that only the training losses and samplers read: two model files
    that differ only in such fields detect alike from the same weights (topnet average relies
    on it)."""
    return dataclasses.field(default=default, metadata={'training_only': True})


@dataclass(frozen=True)
class DetectorConfig:
    """The two-stage detector: extractor, anchors, RPN, second stage, losses, postprocess.

    Defaults are the paper's Net 1 (Faster R-CNN, ResNet-101, B1). Distances are metres,
    strides in grid cells. ``light_*`` fields apply to the 'light' backbone and box head only,
    ``rfcn_*`` to the R-FCN second stage, ``inception_depth_multiplier`` to the Inception v2
    extractor and its Mixed_5 box head. ``rotated_code_weights`` left empty take the
    encoding's ROTATED_CODE_WEIGHTS. The fields whose default is wrapped in
    ``_training_only`` are read by training alone (TRAINING_ONLY_FIELDS).
    """

    meta_architecture: str = 'faster_rcnn'
    backbone: str = 'resnet101'
    norm: str = 'batch'
    feature_stride: int = 16
    light_widths: tuple[int, ...] = (24, 32, 64, 128)
    light_blocks: tuple[int, ...] = (0, 1, 2, 2)
    light_channels: int = 96
    # Inception v2: every layer's depth times this, at least 16 (the TF API's depth_multiplier
    # and min_depth); 1.0 is the published network.
    inception_depth_multiplier: float = 1.0
    # Anchors (size = sqrt(area); ratio = extent along x / extent along y), axis-aligned.
    anchor_sizes_m: tuple[float, ...] = (1.75, 2.5, 9.0, 22.0)
    anchor_ratios: tuple[float, ...] = (1.0, 2.0, 0.5)
    # First stage.
    rpn_channels: int = 512
    rpn_positive_iou: float = _training_only(0.7)
    rpn_negative_iou: float = _training_only(0.3)
    # Each box's best anchor is positive whatever its IoU (TF's force_match_for_each_row); with
    # top_k > 1 also its next top_k - 1 best anchors of IoU >= rpn_force_match_min_iou.
    rpn_force_match_top_k: int = _training_only(1)
    rpn_force_match_min_iou: float = _training_only(0.0)
    # Boxes of a footprint (length x width) under rpn_small_box_m2 (0: none) make anchors
    # negatives only below rpn_small_box_negative_iou, a wider ignore band around them.
    rpn_small_box_m2: float = _training_only(0.0)
    rpn_small_box_negative_iou: float = _training_only(0.3)
    rpn_batch_size: int = _training_only(256)
    rpn_positive_fraction: float = _training_only(0.5)
    rpn_nms_iou: float = 0.7
    rpn_pre_nms_train: int = _training_only(2000)
    rpn_pre_nms_test: int = 1000
    rpn_post_nms_train: int = _training_only(300)
    rpn_post_nms_test: int = 300
    rpn_min_size_m: float = 0.05
    # Second stage. Faster R-CNN crops crop_size x crop_size samples and max-pools them 2 x 2
    # (14 -> 7); R-FCN splits the crop_size x crop_size samples of an RoI into
    # rfcn_spatial_bins x rfcn_spatial_bins position-sensitive bins (the TF API's sample
    # config: 18 samples, 3 x 3 bins of 6 x 6) on maps from rfcn_depth channels.
    crop_size: int = 14
    rfcn_spatial_bins: int = 3
    rfcn_depth: int = 1024
    # Crop each RoI over at least this extent per axis (m), centred on it; 0: the RoI itself
    # (the paper). A pedestrian's 0.8 m RoI spans under one stride-8 feature cell (1.2 m), so
    # its tight crop is one interpolated feature vector; a wider one shows the head what is
    # around it. Box codes stay relative to the RoI.
    roi_min_crop_m: float = 0.0
    box_head: str = 'resnet_conv5'
    light_head_channels: int = 48
    light_head_hidden: int = 256
    roi_batch_size: int = _training_only(64)
    roi_positive_fraction: float = _training_only(0.25)
    roi_positive_iou: float = _training_only(0.5)
    add_gt_proposals: bool = _training_only(False)
    # Draw second-stage positives round-robin over the objects (one per object first), so
    # that the few pedestrians of a frame are not crowded out by the proposals on its cars.
    roi_balance_objects: bool = _training_only(False)
    box_encoding: str = 'B1'
    heading_classifier: bool = False
    axis_code_weights: tuple[float, ...] = (10.0, 10.0, 5.0, 5.0)
    rotated_code_weights: tuple[float, ...] = ()
    # Loss weights: L_rpn + L_cls + 2 L_loc1 + 2 L_loc2 (+ heading).
    rpn_objectness_weight: float = _training_only(1.0)
    rpn_box_weight: float = _training_only(2.0)
    classification_weight: float = _training_only(1.0)
    axis_box_weight: float = _training_only(2.0)
    rotated_box_weight: float = _training_only(2.0)
    heading_weight: float = _training_only(1.0)
    # Postprocess.
    score_threshold: float = 0.3
    nms: str = 'axis_aligned'
    nms_iou: float = 0.6
    max_detections: int = 100

    def __post_init__(self) -> None:
        owner = 'DetectorConfig'
        for name in ('light_widths', 'light_blocks'):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        for name in (
            'anchor_sizes_m',
            'anchor_ratios',
            'axis_code_weights',
            'rotated_code_weights',
        ):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        if not self.rotated_code_weights and self.box_encoding in ROTATED_CODE_WEIGHTS:
            object.__setattr__(
                self, 'rotated_code_weights', ROTATED_CODE_WEIGHTS[self.box_encoding]
            )
        _choice(owner, 'meta_architecture', self.meta_architecture, META_ARCHITECTURES)
        _choice(owner, 'backbone', self.backbone, BACKBONES)
        _choice(owner, 'norm', self.norm, NORM_KINDS)
        _choice(owner, 'box_head', self.box_head, BOX_HEADS)
        _choice(owner, 'box_encoding', self.box_encoding, BOX_ENCODINGS)
        _choice(owner, 'nms', self.nms, NMS_KINDS)
        if self.backbone != 'light' and self.feature_stride != 16:
            raise ConfigError(
                f'{owner}: the ResNets and Inception v2 end at feature_stride 16, '
                f'got {self.feature_stride}'
            )
        if self.feature_stride not in (8, 16):
            raise ConfigError(
                f'{owner}: feature_stride must be 8 or 16, got {self.feature_stride}'
            )
        resnet = self.backbone.startswith('resnet')
        if self.meta_architecture == 'rfcn' and (self.box_head != 'resnet_conv5' or not resnet):
            raise ConfigError(
                f'{owner}: rfcn runs ResNet conv5 once on the whole feature map: '
                f'it needs a resnet18/50/101 backbone and box_head resnet_conv5, '
                f'got {self.backbone!r} and {self.box_head!r}'
            )
        if self.box_head == 'resnet_conv5' and not resnet:
            raise ConfigError(
                f'{owner}: box_head resnet_conv5 needs a ResNet backbone, got {self.backbone!r}'
            )
        if not (
            math.isfinite(self.inception_depth_multiplier) and self.inception_depth_multiplier > 0
        ):
            raise ConfigError(
                f'{owner}: inception_depth_multiplier must be > 0, got '
                f'{self.inception_depth_multiplier}'
            )
        if len(self.light_widths) != 4 or len(self.light_blocks) != 4:
            raise ConfigError(f'{owner}: light_widths and light_blocks need 4 values each')
        if not self.anchor_sizes_m or not self.anchor_ratios:
            raise ConfigError(f'{owner}: anchor_sizes_m and anchor_ratios must not be empty')
        if any(not (v > 0) for v in (*self.anchor_sizes_m, *self.anchor_ratios)):
            raise ConfigError(f'{owner}: anchor sizes and ratios must be > 0')
        if len(self.axis_code_weights) != 4:
            raise ConfigError(f'{owner}: axis_code_weights needs 4 values')
        expected = len(ROTATED_CODE_WEIGHTS[self.box_encoding])
        if len(self.rotated_code_weights) != expected:
            got = len(self.rotated_code_weights)
            raise ConfigError(
                f'{owner}: rotated_code_weights needs {expected} values for '
                f'{self.box_encoding}, got {got}'
            )
        if any(not (w > 0) for w in (*self.axis_code_weights, *self.rotated_code_weights)):
            raise ConfigError(f'{owner}: code weights must be > 0')
        counts = (
            'light_channels',
            'rpn_channels',
            'rpn_batch_size',
            'rpn_pre_nms_train',
            'rpn_pre_nms_test',
            'rpn_post_nms_train',
            'rpn_post_nms_test',
            'crop_size',
            'light_head_channels',
            'light_head_hidden',
            'roi_batch_size',
            'max_detections',
            'rpn_force_match_top_k',
            'rfcn_spatial_bins',
            'rfcn_depth',
        )
        for name in counts:
            if int(getattr(self, name)) < 1:
                raise ConfigError(f'{owner}: {name} must be >= 1, got {getattr(self, name)}')
        if self.meta_architecture == 'faster_rcnn' and self.crop_size % 2:
            raise ConfigError(
                f'{owner}: crop_size must be even (2 x 2 max-pool), got {self.crop_size}'
            )
        if self.meta_architecture == 'rfcn' and self.crop_size % self.rfcn_spatial_bins:
            raise ConfigError(
                f'{owner}: rfcn needs crop_size divisible by rfcn_spatial_bins, '
                f'got {self.crop_size} and {self.rfcn_spatial_bins}'
            )
        unit = (
            'rpn_positive_iou',
            'rpn_negative_iou',
            'rpn_force_match_min_iou',
            'rpn_small_box_negative_iou',
            'rpn_positive_fraction',
            'rpn_nms_iou',
            'roi_positive_fraction',
            'roi_positive_iou',
            'score_threshold',
            'nms_iou',
        )
        for name in unit:
            value = float(getattr(self, name))
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f'{owner}: {name} must be in [0, 1], got {value}')
        if self.rpn_negative_iou > self.rpn_positive_iou:
            raise ConfigError(f'{owner}: rpn_negative_iou must be <= rpn_positive_iou')
        if self.rpn_small_box_negative_iou > self.rpn_positive_iou:
            raise ConfigError(f'{owner}: rpn_small_box_negative_iou must be <= rpn_positive_iou')
        weights = (
            'rpn_objectness_weight',
            'rpn_box_weight',
            'classification_weight',
            'axis_box_weight',
            'rotated_box_weight',
            'heading_weight',
        )
        for name in weights:
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f'{owner}: {name} must be >= 0, got {value}')
        if not (math.isfinite(self.rpn_small_box_m2) and self.rpn_small_box_m2 >= 0):
            raise ConfigError(f'{owner}: rpn_small_box_m2 must be >= 0 m^2')
        if not (math.isfinite(self.roi_min_crop_m) and self.roi_min_crop_m >= 0):
            raise ConfigError(f'{owner}: roi_min_crop_m must be >= 0 m, got {self.roi_min_crop_m}')
        if not (math.isfinite(self.rpn_min_size_m) and self.rpn_min_size_m >= 0):
            raise ConfigError(f'{owner}: rpn_min_size_m must be >= 0 m')

    def to_dict(self) -> dict[str, Any]:
        """Plain types, for checkpoints and YAML."""
        return dataclass_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DetectorConfig:
        """Inverse of to_dict; unknown keys are an error."""
        try:
            kwargs: dict[str, Any] = {
                k: tuple(v) if isinstance(v, list) else v for k, v in data.items()
            }
            return cls(**kwargs)
        except TypeError as err:
            raise ConfigError(f'DetectorConfig: bad fields {sorted(data)}: {err}') from None


# The DetectorConfig fields marked training-only (see _training_only).
TRAINING_ONLY_FIELDS: frozenset[str] = frozenset(
    f.name for f in fields(DetectorConfig) if f.metadata.get('training_only')
)


@dataclass(frozen=True)
class ModelConfig:
    """Everything a model file carries besides its weights: grid, features, detector, classes.

    ``features`` is a FEATURE_SETS name (stored canonical: 'F1star' becomes 'F1*');
    ``class_names`` index the ``label`` of Boxes; ``class_heights_m`` (left empty: the
    CLASS_HEIGHTS_M priors) give a detection its height where its cells hold none;
    ``class_max_heights_m`` and ``class_min_spans_m`` (left empty: CLASS_MAX_HEIGHTS_M and
    CLASS_MIN_SPANS_M, 0 where a class has none) drop a detection measured taller, or whose
    points span less, than its class allows; 0 means no limit. Model files written before the
    fields existed get the defaults.
    """

    name: str = 'default'
    grid: GridSpec = GridSpec()
    features: str = 'F1'
    detector: DetectorConfig = DetectorConfig()
    class_names: tuple[str, ...] = KITTI_CLASSES
    class_heights_m: tuple[float, ...] = ()
    class_max_heights_m: tuple[float, ...] = ()
    class_min_spans_m: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.grid, GridSpec) or not isinstance(self.detector, DetectorConfig):
            raise ConfigError('ModelConfig: grid must be a GridSpec, detector a DetectorConfig')
        object.__setattr__(self, 'features', feature_set(self.features).name)
        object.__setattr__(self, 'class_names', tuple(str(c) for c in self.class_names))
        if not self.class_names or len(set(self.class_names)) != len(self.class_names):
            raise ConfigError(
                f'ModelConfig {self.name}: class_names must be non-empty and '
                f'unique, got {list(self.class_names)}'
            )
        heights = tuple(float(h) for h in self.class_heights_m) or tuple(
            CLASS_HEIGHTS_M.get(c, _DEFAULT_HEIGHT_M) for c in self.class_names
        )
        if len(heights) != len(self.class_names) or any(not (h > 0) for h in heights):
            raise ConfigError(
                f'ModelConfig {self.name}: class_heights_m needs one height > 0 '
                f'per class ({len(self.class_names)})'
            )
        object.__setattr__(self, 'class_heights_m', heights)
        for key, defaults in (
            ('class_max_heights_m', CLASS_MAX_HEIGHTS_M),
            ('class_min_spans_m', CLASS_MIN_SPANS_M),
        ):
            limits = tuple(float(h) for h in getattr(self, key)) or tuple(
                defaults.get(c, 0.0) for c in self.class_names
            )
            if len(limits) != len(self.class_names) or any(not (h >= 0) for h in limits):
                raise ConfigError(
                    f'ModelConfig {self.name}: {key} needs one height >= 0 '
                    f'(0: no limit) per class '
                    f'({len(self.class_names)})'
                )
            object.__setattr__(self, key, limits)

    @property
    def feature_set(self) -> FeatureSet:
        """The FeatureSet named by ``features`` (the one in this code's FEATURE_SETS)."""
        return feature_set(self.features)

    @property
    def num_classes(self) -> int:
        """K, the number of object classes (the classifier has K + 1 outputs)."""
        return len(self.class_names)

    def to_dict(self) -> dict[str, Any]:
        """Plain types, for checkpoints and YAML."""
        return dataclass_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of to_dict; unknown keys are an error."""
        try:
            fields = dict(data)
            fields['grid'] = GridSpec.from_dict(fields.pop('grid', {}))
            fields['detector'] = DetectorConfig.from_dict(fields.pop('detector', {}))
            for key in (
                'class_names',
                'class_heights_m',
                'class_max_heights_m',
                'class_min_spans_m',
            ):
                if key in fields:
                    fields[key] = tuple(fields[key])
            return cls(**fields)
        except (TypeError, AttributeError) as err:
            raise ConfigError(f'ModelConfig: bad fields {sorted(data)}: {err}') from None


def _paper_net(name: str, **changes: Any) -> ModelConfig:
    grid = GridSpec.preset(changes.pop('cell_size', 0.15))
    features = changes.pop('features', 'F1')
    detector = DetectorConfig(**changes)
    return ModelConfig(name, grid, features, detector, PAPER_CLASSES)


# The paper's Table 2, one parameter varied at a time from Net 1, plus `default`: a light net
# for one CPU thread (F1 at 0.15 m, B1 with the heading classifier, stride 8, rotated NMS).
MODEL_PRESETS: dict[str, ModelConfig] = {
    'net1': _paper_net('net1'),
    'net2': _paper_net('net2', meta_architecture='rfcn', crop_size=18),
    'net3': _paper_net('net3', backbone='inception_v2', box_head='inception_v2_mixed5'),
    'net4': _paper_net('net4', features='F2'),
    'net5': _paper_net('net5', cell_size=0.10),
    'net6': _paper_net('net6', box_encoding='B2'),
    'net7': _paper_net('net7', features='F3'),
    'net8': _paper_net('net8', features='F1*'),
    'default': ModelConfig(
        'default',
        GridSpec.preset(0.15),
        'F1',
        DetectorConfig(
            backbone='light',
            feature_stride=8,
            anchor_sizes_m=(1.0, 1.75, 2.5, 4.5),
            rpn_channels=64,
            # At 1.2 m anchor spacing a pedestrian's best anchor IoU is 0.2-0.5 and a car's
            # rarely reaches 0.7: each box trains its 4 best anchors (IoU >= 0.1), and around
            # pedestrians and cyclists (footprints under 2 m^2; a car's is 6.5) only anchors
            # below IoU 0.15 count as negatives.
            rpn_force_match_top_k=4,
            rpn_force_match_min_iou=0.1,
            rpn_small_box_m2=2.0,
            rpn_small_box_negative_iou=0.15,
            rpn_pre_nms_test=600,
            rpn_post_nms_test=100,
            box_head='light',
            add_gt_proposals=True,
            roi_balance_objects=True,
            heading_classifier=True,
            nms='rotated',
            nms_iou=0.3,
        ),
        KITTI_CLASSES,
    ),
}


def model_preset(name: str) -> ModelConfig:
    """A ModelConfig by preset name ('net1'..'net8', 'default'), case-insensitive."""
    key = str(name).strip().lower()
    if key not in MODEL_PRESETS:
        raise ConfigError(f'unknown model preset {name!r}; known: {list(MODEL_PRESETS)}')
    return MODEL_PRESETS[key]


# ModelConfig fields that ``with_detector_settings`` accepts beside the DetectorConfig ones.
MODEL_LEVEL_SETTINGS = ('features', 'cell_size')


def with_detector_settings(config: ModelConfig, items: Sequence[str]) -> ModelConfig:
    """``config`` with DetectorConfig fields set from ``FIELD=VALUE`` strings.

    Values are Python literals (``0.5``, ``True``, ``(1.0, 2.0)``; lists become tuples), else
    taken as strings. Two model-level fields are accepted as well, so that one preset can be
    varied the way the paper's Table 2 varies Net 1: ``features`` (a FEATURE_SETS name) and
    ``cell_size`` (m; the grid keeps the preset's ranges). Unknown fields and invalid values
    fail naming the field.
    """
    known = {f.name for f in fields(DetectorConfig)} | set(MODEL_LEVEL_SETTINGS)
    changes: dict[str, Any] = {}
    for item in items:
        key, eq, text = item.partition('=')
        key = key.strip()
        if not eq or key not in known:
            raise ConfigError(
                f'detector setting {item!r}: expected FIELD=VALUE with FIELD one of '
                f'the DetectorConfig fields, e.g. roi_batch_size=128'
            )
        try:
            value: Any = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            value = text.strip()
        changes[key] = tuple(value) if isinstance(value, list) else value
    if not changes:
        return config
    features = changes.pop('features', config.features)
    cell_size = changes.pop('cell_size', config.grid.cell_size)
    old = config.detector
    if (
        'box_encoding' in changes
        and 'rotated_code_weights' not in changes
        and old.rotated_code_weights == ROTATED_CODE_WEIGHTS.get(old.box_encoding)
    ):
        # The preset's code weights were its encoding's defaults: take the new encoding's.
        changes['rotated_code_weights'] = ()
    try:
        grid = replace(config.grid, cell_size=float(cell_size))
        detector = replace(config.detector, **changes)
        return replace(config, grid=grid, features=str(features), detector=detector)
    except (TypeError, ValueError) as err:
        raise ConfigError(f'detector settings {list(items)}: {err}') from None
