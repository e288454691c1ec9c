"""The two learning stages of the main job, cached by content key.

- ``train_qnn``: both QNN decoders (PCA + MLP and the pixel CNN, paper §3.2)
  trained on ``OUT/<scene>/quasistatic.h5``; the one with the lower
  validation error (mm, world frame) is the bundle used downstream,
  ``OUT/<scene>/qnn/qnn.pt``.
- ``fit_springs``: per surface vertex ``ks, kd`` (paper §6) fitted with the
  robust Levenberg-Marquardt fit on the scene's TRAIN motion: target
  ``x_net(θ_n)`` of the chosen QNN through the motion's poses, ground truth
  the backward-Euler ``x_D``, ``dt = 1/fps``; written to ``OUT/<scene>/springs.npz``.

Each stage writes a manifest (``qnn/manifest.json``, ``springs.json``) with the
content key of its inputs: the upstream file's ``scene_hash``, the settings and the
code version (``pipelines.manifest.LEARN_VERSION``, ``qnn.config.CODE_VERSION``). A call
whose key matches the manifest (and whose outputs exist) returns at once with
``reused=True`` and trains nothing.

``qnn_stage``, ``springs_stage`` and ``motions`` (the motion data they read and the seeded
train/test motions) are the modules; this package only names their public functions.
"""
from .motions import MotionData, evaluation_scene, motion_data, step_motion
from .qnn_stage import LearnReport, QNNSettings, qnn_dir, surface_transforms, train_qnn
from .springs_stage import SpringSettings, fit_springs, load_springs, qnn_positions

__all__ = ["MotionData", "evaluation_scene", "motion_data", "step_motion", "LearnReport", "QNNSettings",
           "qnn_dir", "surface_transforms", "train_qnn", "SpringSettings", "fit_springs", "load_springs",
           "qnn_positions"]
