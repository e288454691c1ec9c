"""Inference bundle: ``x_net(θ) = skin(θ) + R(θ) d_net(θ)`` for a batch
of poses, the function the spring stage consumes (paper §3.2); R is the
polar rotation of each vertex's blended skinning transform (``local_frames``).

A bundle (``QNN.save`` / ``QNN.load``, one torch file) carries the weights,
the model and train configs, the target normalisation (buffers), the joint
list, the scene/rig/bone names, the code version and, optionally, a
``SkinRig`` of the region so it can skin without the character asset.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .config import CHECKPOINT_FORMAT, CODE_VERSION, CNNConfig, PCAMLPConfig, TrainConfig
from .data import QuasistaticData, check_identity
from .models import QNNModel, build_model
from .skin import SkinRig, local_frames, rotation_features, skinned_positions, world_displacements
from .train import TrainResult, predict
from .uvmap import uv_samples


@dataclass(frozen=True, eq=False)
class QNN:
    """A trained quasistatic network ready for inference.

    bones : the rig's bone names (theta is (P, len(bones), 3));
    joints / joint_index : (J,) the bones feeding the network;
    skin : optional SkinRig of the region surface (rest V (n, 3), W (n, b)).
    """
    model: QNNModel
    kind: str
    model_config: CNNConfig | PCAMLPConfig
    train_config: TrainConfig
    scene: str
    rig: str
    bones: tuple
    joints: tuple
    joint_index: np.ndarray
    n_vertices: int
    scene_hash: str = ""
    data_code_version: str = ""
    code_version: str = CODE_VERSION
    skin: SkinRig | None = None
    surface: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)

    @classmethod
    def from_training(cls, result: TrainResult, data: QuasistaticData, skin: SkinRig | None = None,
                      metrics: dict | None = None) -> "QNN":
        """Bundle a ``train`` result with the identity of the dataset it saw."""
        if skin is not None and skin.V.shape[0] != data.n_vertices:
            raise ValueError(f"skin has {skin.V.shape[0]} vertices, dataset {data.n_vertices}; "
                             f"pass the SkinRig of the dataset's region surface")
        return cls(result.model, result.kind, result.model_config, result.train_config, data.scene, data.rig,
                   tuple(data.bones), tuple(result.joints), np.asarray(result.joint_index), data.n_vertices,
                   data.scene_hash, data.code_version, CODE_VERSION, skin,
                   {"uv": data.uv, "face_uv": data.face_uv, "F": data.F, "source": data.source},
                   dict(metrics or {}))

    # -- checks ---------------------------------------------------------------
    def check_theta(self, theta) -> np.ndarray:
        """theta as (P, b, 3) float64; ValueError naming the problem otherwise."""
        t = np.asarray(theta, np.float64)
        if t.ndim == 2:
            t = t[None]
        if t.ndim != 3 or t.shape[2] != 3:
            raise ValueError(f"theta must be (P, b, 3) Euler XYZ angles, got {t.shape}")
        if t.shape[1] != len(self.bones):
            raise ValueError(f"theta has {t.shape[1]} joints but the model's rig '{self.rig}' has "
                             f"{len(self.bones)} bones; pass poses of rig '{self.rig}' (scene '{self.scene}')")
        if not np.isfinite(t).all():
            raise ValueError(f"theta has NaN/inf in {int((~np.isfinite(t)).any((1, 2)).sum())} poses; "
                             f"fix the pose source")
        return t

    def check_dataset(self, data: QuasistaticData) -> None:
        """Refuse a dataset of another scene, rig or bone list (names the mismatch)."""
        check_identity(data, self.scene, self.rig, self.bones)

    # -- inference ------------------------------------------------------------
    def features(self, theta) -> np.ndarray:
        """(P, J*9) float32 network input of poses theta (P, b, 3)."""
        return rotation_features(self.check_theta(theta), self.joint_index)

    def d_local(self, theta) -> np.ndarray:
        """(P, n, 3) float64 displacement in the local skinning frame, metres."""
        return predict(self.model, self.features(theta))

    def x_net(self, theta, transforms: Callable | None = None, rest: np.ndarray | None = None) -> np.ndarray:
        """Skinning + QNN positions (P, n, 3) float64.

        transforms : optional theta (P, b, 3) -> (P, n, 3, 4) blended skinning
            transforms of the region's surface vertices (e.g. from
            ``tetmesh.skinning.lbs_transforms``); default: the bundled SkinRig.
        rest : (n, 3) rest surface positions (default: the SkinRig's).
        """
        t = self.check_theta(theta)
        if transforms is None and self.skin is None:
            raise ValueError("this bundle has no SkinRig: pass transforms=theta->(P, n, 3, 4) "
                             "(and rest=(n, 3)) from the character's skinning")
        A = np.asarray((transforms or self.skin.transforms)(t), np.float64)
        V = rest if rest is not None else (self.skin.V if self.skin is not None else None)
        if V is None:
            raise ValueError("pass rest=(n, 3) rest surface vertices with transforms=")
        if A.shape != (len(t), self.n_vertices, 3, 4):
            raise ValueError(f"transforms returned {A.shape}, need (P={len(t)}, n={self.n_vertices}, 3, 4)")
        return skinned_positions(A, np.asarray(V, np.float64)) + world_displacements(local_frames(A), self.d_local(t))

    # -- persistence ----------------------------------------------------------
    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {k: torch.as_tensor(np.asarray(v)) for k, v in self.surface.items()}
        blob = {
            "format": CHECKPOINT_FORMAT, "code_version": self.code_version, "kind": self.kind,
            "model_config": self.model_config.to_dict(), "train_config": self.train_config.to_dict(),
            "scene": self.scene, "rig": self.rig, "bones": list(self.bones), "joints": list(self.joints),
            "joint_index": torch.as_tensor(self.joint_index), "n_vertices": self.n_vertices,
            "scene_hash": self.scene_hash, "data_code_version": self.data_code_version,
            "in_features": 9 * len(self.joints), "state_dict": self.model.state_dict(), "surface": arrays,
            "skin": None if self.skin is None else {k: torch.as_tensor(v) for k, v in self.skin.to_arrays().items()},
            "metrics": self.metrics,
        }
        from tetmesh.io import atomic_write
        return atomic_write(path, "wb", lambda f: torch.save(blob, f))

    @classmethod
    def load(cls, path) -> "QNN":
        """Read a bundle written by ``save``; refuses a newer checkpoint format."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"no QNN bundle at {path}: train one first (qnn.train + QNN.save)")
        blob = torch.load(path, map_location="cpu", weights_only=True)
        if int(blob.get("format", -1)) > CHECKPOINT_FORMAT:
            raise ValueError(f"{path}: checkpoint format {blob['format']} is newer than this code "
                             f"({CHECKPOINT_FORMAT}); update fleshforge")
        kind = blob["kind"]
        mcfg = (CNNConfig if kind == "cnn" else PCAMLPConfig).from_dict(blob["model_config"])
        tcfg = TrainConfig.from_dict(blob["train_config"])
        sd, n, surf = blob["state_dict"], int(blob["n_vertices"]), blob["surface"]
        if kind == "cnn":
            points = uv_samples(surf["F"].numpy(), surf["face_uv"].numpy(), surf["uv"].numpy(), n)
            model = build_model("cnn", blob["in_features"], mcfg, points=points, n=n)
        else:
            pca = {k: torch.zeros_like(sd[f"decoder.{k}"]) for k in ("basis", "scale", "mean")}
            model = build_model("pca", blob["in_features"], mcfg, pca=pca)
        model.load_state_dict(sd)
        model.eval()
        skin = None if blob["skin"] is None else SkinRig(**{k: v.numpy() for k, v in blob["skin"].items()})
        return cls(model, kind, mcfg, tcfg, blob["scene"], blob["rig"], tuple(blob["bones"]), tuple(blob["joints"]),
                   blob["joint_index"].numpy(), n, blob["scene_hash"], blob["data_code_version"],
                   blob["code_version"], skin, {k: v.numpy() for k, v in surf.items()}, dict(blob["metrics"]))
