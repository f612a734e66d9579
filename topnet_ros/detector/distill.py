"""Knowledge distillation: a lighter student learns from a trained teacher beside its labels.

A student made by removing blocks from the teacher (``light_blocks``) keeps the teacher's
feature map (channels, stride) and anchors, so it can be told, for every training frame, what
the teacher computes there (Romero et al., "FitNets", ICLR 2015; Chen et al., "Learning
Efficient Object Detection Models with Knowledge Distillation", NeurIPS 2017):

- **features**: the squared error between the student's and the teacher's backbone output,
  relative to the teacher's mean square (so that 1 means "as far off as zeros"), averaged
  over cells and channels;
- **objectness**: the KL divergence of the student's RPN objectness from the teacher's, per
  anchor (Bernoulli), averaged; it carries the teacher's soft scores where labels are hard
  or absent (ignored anchors, small objects).

The sum, times a weight, is added to the detection loss. The teacher runs in eval mode, frozen,
on the same augmented images.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from topnet_ros.detector.model import TopNetDetector
from topnet_ros.errors import ConfigError


class Distiller:
    """The teacher of a training run and the distillation loss against it.

    Args:
        teacher: the trained detector (put in eval mode and frozen here).
        student: the detector being trained; its grid, features, feature map and anchors must
            be the teacher's.
        weight: factor on the distillation loss (> 0).
    """

    def __init__(self, teacher: TopNetDetector, student: TopNetDetector, weight: float) -> None:
        if not weight > 0:
            raise ConfigError(f'distillation: weight must be > 0, got {weight}')
        t, s = teacher.config, student.config
        mismatch = [
            what
            for what, a, b in (
                ('grid', t.grid, s.grid),
                ('feature set', teacher.feature_set, student.feature_set),
                ('feature stride', t.detector.feature_stride, s.detector.feature_stride),
                ('feature channels', teacher.backbone.out_channels, student.backbone.out_channels),
                (
                    'anchors',
                    (t.detector.anchor_sizes_m, t.detector.anchor_ratios),
                    (s.detector.anchor_sizes_m, s.detector.anchor_ratios),
                ),
            )
            if a != b
        ]
        if mismatch:
            raise ConfigError(
                f'distillation: the teacher differs from the student in {", ".join(mismatch)}; '
                "a student needs the teacher's input, feature map and anchors"
            )
        self.teacher = teacher.eval()
        for p in self.teacher.parameters():
            p.requires_grad_(False)
        self.weight = float(weight)
        self._features: Tensor | None = None
        student.backbone.register_forward_hook(self._keep)

    def _keep(self, module: nn.Module, inputs: object, output: Tensor) -> None:
        self._features = output

    def loss(self, images: Tensor, student_objectness: Tensor) -> Tensor:
        """The weighted distillation loss for the student's last forward on ``images``.

        Args:
            images: (B, C, rows, cols) the batch the student just ran on.
            student_objectness: (B, N) its RPN objectness logits.
        """
        features = self._features
        if features is None:
            raise ConfigError('distillation: the student has not run on these images')
        self._features = None
        with torch.no_grad():
            t_features = self.teacher.backbone(images)
            t_logits, _ = self.teacher.rpn.head(t_features)
        t_features, t_logits = t_features.float(), t_logits.float()
        scale = t_features.pow(2).mean().clamp(min=1e-12)
        mimic = (features.float() - t_features).pow(2).mean() / scale
        p = torch.sigmoid(t_logits)
        s_logits = student_objectness.float()
        # KL(p || q) of Bernoulli per anchor: BCE(student, p) - BCE(teacher, p).
        kl = F.binary_cross_entropy_with_logits(s_logits, p) - F.binary_cross_entropy_with_logits(
            t_logits, p
        )
        return self.weight * (mimic + kl)
