"""The quasistatic dataset the network trains on (HDF5, written by pipelines).

Layout (one file per scene)::

    attrs    scene (str), rig (str), bones (JSON list), surface_vertices (int),
             code_version (str), scene_hash (str)
             optional: joints (JSON list: bones that move the region),
                       qs_solve_s (float: median quasistatic solve per pose)
    theta     (P, b, 3) float64  Euler XYZ per bone
    x_skin    (P, n, 3) float32  skinned surface vertices of the region
    x_qs      (P, n, 3) float32  quasistatic solution at the same vertices
    d_local   (P, n, 3) float32  x_qs - x_skin in the local skinning frame
    converged (P,) bool
    sample_id (P,) int64
    optional: A_rot (P, n, 3, 3) float32  local frames R (d_world = R d_local),
              the polar rotation of the blended skinning 3x3 (pipelines.store)
    optional: dd_local (P, k, n, 3) float32  d d_local / d theta[p].ravel()[sens_columns],
              sens_columns (k,) int64, has_sens (P,) bool (rows without one are zeros)
    /surface  uv (u, 2), face_uv (k, 3), F (k, 3), source (n,) int64

Only converged samples are kept.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import h5py
import numpy as np


class DatasetError(ValueError):
    """A dataset that cannot be used as given; the message names what and how to fix it."""


@dataclass(frozen=True, eq=False)
class QuasistaticData:
    """Converged quasistatic samples of one scene region.

    theta : (P, b, 3) float64 Euler XYZ per bone (b = len(bones))
    x_skin, x_qs, d_local : (P, n, 3) float32
    sample_id : (P,) int64
    uv : (u, 2) float64, face_uv : (k, 3) int64, F : (k, 3) int64, source : (n,) int64
    A_rot : (P, n, 3, 3) float32 or None
    dd_local : (P, k, n, 3) float32 or None, d d_local / d theta[p].ravel()[sens_columns]
    sens_columns : (k,) int64 or None, has_sens : (P,) bool or None
    """
    scene: str
    rig: str
    bones: tuple
    joints: tuple
    code_version: str
    scene_hash: str
    theta: np.ndarray
    x_skin: np.ndarray
    x_qs: np.ndarray
    d_local: np.ndarray
    sample_id: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray
    F: np.ndarray
    source: np.ndarray
    A_rot: np.ndarray | None = None
    dd_local: np.ndarray | None = None
    sens_columns: np.ndarray | None = None
    has_sens: np.ndarray | None = None
    qs_solve_s: float | None = None
    dropped: int = 0

    @property
    def n_poses(self) -> int:
        return len(self.theta)

    @property
    def n_vertices(self) -> int:
        return self.x_skin.shape[1]

    def subset(self, idx: np.ndarray) -> "QuasistaticData":
        """The samples ``idx`` (poses), surface unchanged."""
        A = None if self.A_rot is None else self.A_rot[idx]
        dd = None if self.dd_local is None else self.dd_local[idx]
        has = None if self.has_sens is None else self.has_sens[idx]
        return replace(self, theta=self.theta[idx], x_skin=self.x_skin[idx], x_qs=self.x_qs[idx],
                       d_local=self.d_local[idx], sample_id=self.sample_id[idx], A_rot=A,
                       dd_local=dd, has_sens=has)

    @property
    def has_sensitivity(self) -> bool:
        """Whether any sample carries its ``dd_local``."""
        return self.dd_local is not None and bool(np.any(self.has_sens))

    def require_sensitivity(self) -> None:
        """Raise ``DatasetError`` unless the samples carry ``dd_local`` (Sobolev training)."""
        if not self.has_sensitivity:
            raise DatasetError(f"{self.scene}: the dataset has no sensitivity dd_local (written before it "
                               f"was published, or the physics has none); rerun `fleshforge dataset --scene "
                               f"{self.scene}` (it reassembles from the stored samples) or set sobolev_weight = 0")


def identity_mismatch(data: QuasistaticData, scene: str | None = None, rig: str | None = None,
                      bones=None) -> str | None:
    """A sentence naming the first of scene / rig / bones that differs, or None."""
    if scene is not None and data.scene != scene:
        return f"scene: dataset is '{data.scene}', model is '{scene}'"
    if rig is not None and data.rig != rig:
        return f"rig: dataset is '{data.rig}', model is '{rig}'"
    if bones is not None and tuple(data.bones) != tuple(bones):
        extra = [b for b in data.bones if b not in bones][:3]
        missing = [b for b in bones if b not in data.bones][:3]
        return (f"bones: dataset has {len(data.bones)} bones, model {len(bones)} "
                f"(dataset-only {extra}, model-only {missing}, or a different order)")
    return None


def check_identity(data: QuasistaticData, scene=None, rig=None, bones=None) -> None:
    """Raise ``DatasetError`` if the dataset is of another scene, rig or bone list."""
    m = identity_mismatch(data, scene, rig, bones)
    if m:
        raise DatasetError(f"{data.scene}: dataset does not match the model ({m}); "
                           f"train a model on this dataset or load the dataset of the model's scene")


def _attr_str(a) -> str:
    return a.decode() if isinstance(a, bytes) else str(a)


def load_quasistatic(path, scene: str | None = None, rig: str | None = None,
                     bones=None) -> QuasistaticData:
    """Read and validate a quasistatic dataset; keep converged samples only.

    Parameters
    ----------
    path : HDF5 file in the layout of this module's docstring.
    scene, rig, bones : if given, the dataset must match them (else ``DatasetError``).
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"no dataset at {path}: run `make dataset SCENE=<scene>` first")
    with h5py.File(path, "r") as f:
        need_attrs = ("scene", "rig", "bones", "surface_vertices", "code_version", "scene_hash")
        need = ("theta", "x_skin", "x_qs", "d_local", "converged", "sample_id")
        for k in need_attrs:
            if k not in f.attrs:
                raise DatasetError(f"{path}: attribute '{k}' missing; regenerate the dataset")
        for k in need + ("surface/uv", "surface/face_uv", "surface/F", "surface/source"):
            if k not in f:
                raise DatasetError(f"{path}: dataset '{k}' missing; regenerate the dataset")
        file_bones = tuple(json.loads(_attr_str(f.attrs["bones"])))
        joints = tuple(json.loads(_attr_str(f.attrs["joints"]))) if "joints" in f.attrs else ()
        qs = float(f.attrs["qs_solve_s"]) if "qs_solve_s" in f.attrs else None
        arr = {k: f[k][()] for k in need}
        A = f["A_rot"][()] if "A_rot" in f else None
        sens = {k: f[k][()] for k in ("dd_local", "sens_columns", "has_sens")} if "dd_local" in f else {}
        surf = {k: f["surface"][k][()] for k in ("uv", "face_uv", "F", "source")}
        n_attr = int(f.attrs["surface_vertices"])
        data = QuasistaticData(
            scene=_attr_str(f.attrs["scene"]), rig=_attr_str(f.attrs["rig"]), bones=file_bones,
            joints=joints, code_version=_attr_str(f.attrs["code_version"]),
            scene_hash=_attr_str(f.attrs["scene_hash"]),
            theta=np.asarray(arr["theta"], np.float64), x_skin=np.asarray(arr["x_skin"], np.float32),
            x_qs=np.asarray(arr["x_qs"], np.float32), d_local=np.asarray(arr["d_local"], np.float32),
            sample_id=np.asarray(arr["sample_id"], np.int64),
            uv=np.asarray(surf["uv"], np.float64), face_uv=np.asarray(surf["face_uv"], np.int64),
            F=np.asarray(surf["F"], np.int64), source=np.asarray(surf["source"], np.int64),
            A_rot=None if A is None else np.asarray(A, np.float32), qs_solve_s=qs,
            dd_local=np.asarray(sens["dd_local"], np.float32) if sens else None,
            sens_columns=np.asarray(sens["sens_columns"], np.int64) if sens else None,
            has_sens=np.asarray(sens["has_sens"], bool) if sens else None)
    check_identity(data, scene, rig, None if bones is None else tuple(bones))
    _check_arrays(data, n_attr, arr["converged"], path)
    keep = np.flatnonzero(np.asarray(arr["converged"], bool))
    if len(keep) == 0:
        raise DatasetError(f"{path}: no converged samples; check the solver stats of the dataset stage")
    data = replace(data.subset(keep), dropped=int(len(arr["converged"]) - len(keep)))
    return data


def _check_arrays(d: QuasistaticData, n: int, converged, path) -> None:
    P, b = len(d.theta), len(d.bones)
    if d.theta.ndim != 3 or d.theta.shape[1:] != (b, 3):
        raise DatasetError(f"{path}: theta must be (P, {b}, 3) for the {b} bones, got {d.theta.shape}; "
                           f"the pose joint count does not match the rig's bone list")
    for k in ("x_skin", "x_qs", "d_local"):
        a = getattr(d, k)
        if a.shape != (P, n, 3):
            raise DatasetError(f"{path}: {k} must be (P={P}, n={n}, 3), got {a.shape}")
    if np.shape(converged) != (P,) or d.sample_id.shape != (P,):
        raise DatasetError(f"{path}: converged and sample_id must be (P={P},)")
    if d.A_rot is not None and d.A_rot.shape != (P, n, 3, 3):
        raise DatasetError(f"{path}: A_rot must be (P, n, 3, 3), got {d.A_rot.shape}")
    if d.dd_local is not None:
        k = len(d.sens_columns) if d.sens_columns is not None and d.sens_columns.ndim == 1 else -1
        if k < 0 or d.dd_local.shape != (P, k, n, 3) or d.has_sens is None or d.has_sens.shape != (P,):
            raise DatasetError(f"{path}: dd_local must be (P={P}, k, n={n}, 3) with sens_columns (k,) and "
                               f"has_sens (P,), got {d.dd_local.shape}; regenerate the dataset")
        if k and (d.sens_columns.min() < 0 or d.sens_columns.max() >= d.theta[0].size):
            raise DatasetError(f"{path}: sens_columns must index theta[p].ravel() ({d.theta[0].size} angles)")
    ok = np.asarray(converged, bool)
    for k in ("theta", "x_skin", "x_qs", "d_local", "A_rot", "dd_local"):
        a = getattr(d, k)
        if a is not None and not np.isfinite(a[ok]).all():
            bad = np.flatnonzero(~np.isfinite(a[ok]).reshape(ok.sum(), -1).all(1))
            raise DatasetError(f"{path}: NaN/inf in {k} of {len(bad)} converged samples "
                               f"(sample_id {d.sample_id[ok][bad[:5]].tolist()}); "
                               f"mark them unconverged or regenerate them")
    if d.F.ndim != 2 or d.F.shape[1] != 3 or d.F.min() < 0 or d.F.max() >= n:
        raise DatasetError(f"{path}: surface/F must be (k, 3) indices into the {n} vertices")
    if d.face_uv.shape != d.F.shape or d.face_uv.min() < 0 or d.face_uv.max() >= len(d.uv):
        raise DatasetError(f"{path}: surface/face_uv must be {d.F.shape} indices into the {len(d.uv)} uvs")
    if d.source.shape != (n,):
        raise DatasetError(f"{path}: surface/source must be ({n},), got {d.source.shape}")
    if not np.isfinite(d.uv).all():
        raise DatasetError(f"{path}: NaN in surface/uv")


def write_quasistatic(path, *, scene: str, rig: str, bones, theta, x_skin, x_qs, d_local,
                      uv, face_uv, F, source=None, converged=None, sample_id=None, joints=None,
                      A_rot=None, dd_local=None, sens_columns=None, has_sens=None,
                      qs_solve_s=None, code_version: str = "synthetic",
                      scene_hash: str = "synthetic") -> Path:
    """Write a dataset in the layout above (synthetic data, tests, fixtures).

    Shapes as in ``QuasistaticData``; ``converged`` defaults to all True,
    ``sample_id`` to arange(P), ``source`` to arange(n); ``dd_local`` needs
    ``sens_columns``, ``has_sens`` defaults to all True.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    P, n = np.shape(x_skin)[:2]
    with h5py.File(path, "w") as f:
        f.attrs.update(scene=scene, rig=rig, bones=json.dumps(list(bones)), surface_vertices=int(n),
                       code_version=code_version, scene_hash=scene_hash)
        if joints is not None:
            f.attrs["joints"] = json.dumps(list(joints))
        if qs_solve_s is not None:
            f.attrs["qs_solve_s"] = float(qs_solve_s)
        f["theta"] = np.asarray(theta, np.float64)
        for k, v in (("x_skin", x_skin), ("x_qs", x_qs), ("d_local", d_local)):
            f[k] = np.asarray(v, np.float32)
        f["converged"] = np.ones(P, bool) if converged is None else np.asarray(converged, bool)
        f["sample_id"] = np.arange(P, dtype=np.int64) if sample_id is None else np.asarray(sample_id, np.int64)
        if A_rot is not None:
            f["A_rot"] = np.asarray(A_rot, np.float32)
        if dd_local is not None:
            f["dd_local"] = np.asarray(dd_local, np.float32)
            f["sens_columns"] = np.asarray(sens_columns, np.int64)
            f["has_sens"] = np.ones(P, bool) if has_sens is None else np.asarray(has_sens, bool)
        s = f.create_group("surface")
        s["uv"] = np.asarray(uv, np.float64)
        s["face_uv"] = np.asarray(face_uv, np.int64)
        s["F"] = np.asarray(F, np.int64)
        s["source"] = np.arange(n, dtype=np.int64) if source is None else np.asarray(source, np.int64)
    return path
