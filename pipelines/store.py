"""Where samples live: one atomic file per finished sample, HDF5 assembled from them.

Nothing is lost and nothing half-written is ever visible:

- every finished task writes ``OUT/<scene>/<stage>/samples/<key>.npz`` (or
  ``failed/<key>.npz`` for a solve that did not converge) to a temporary name
  in the same directory, fsyncs it and ``os.replace``s it into place; a killed
  run leaves complete files or none. A file that does not read back (truncated,
  wrong key, missing field) is moved to ``corrupt/`` and recomputed.
- the HDF5 file a stage publishes is written to a uniquely named temporary file and
  renamed over the old one only when complete, so readers see the old or the new file.
- every chunk of a published file carries HDF5's ``fletcher32`` checksum and the file a
  ``digest`` attribute (sha256 of every dataset's bytes); ``verify_h5`` checks both, and
  a stage reuses a file only when they hold (a damaged file is rewritten from the samples,
  whose ``.npz`` members carry zip CRC-32s checked on every read).
- a stage holds ``OUT/<scene>/.lock`` (``tetmesh.io.locked``) and the directory belongs
  to one scene file (``claim_output``).

HDF5 schema
-----------
``OUT/<scene>/quasistatic.h5`` (only converged samples are ground truth)::

    attrs     scene, rig, bones (JSON list of the rig's b bone names),
              joints (JSON list: the posed joints), surface_vertices (n),
              code_version, scene_hash (content key of everything below),
              mesh_key, schema ("fleshforge.quasistatic/1"), qs_solve_s (median s),
              d_local_frame, settings (JSON: the whole scene), one attr per
              scene setting ("material.youngs", "pins.mode", ...)
    theta       (P, b, 3) float64   Euler XYZ radians per bone, rest frame
    x_skin      (P, n, 3) float32   LBS positions of the n surface nodes
    x_qs        (P, n, 3) float32   quasistatic equilibrium, surface nodes
    d_local     (P, n, 3) float32   R^T (x_qs - x_skin), R = polar rotation of
                                    the blended skinning transform's 3x3 part
    A_rot       (P, n, 3, 3) float32  that R (d_world = A_rot @ d_local)
    x_qs_volume (P, N, 3) float32   equilibrium of all N mesh nodes
    converged   (P,) bool           all True (failed solves are in /failed)
    sample_id   (P,) int64          index of the pose in the stage's pose list (with
                                    [poses] select = "active", in its candidate pool)
    optional, where the physics has a sensitivity (``pipelines.samples``):
    dd_local    (P, k, n, 3) float32  d d_local / d theta.ravel()[sens_columns] (zeros
                                    where has_sens is False)
    sens_columns (k,) int64         the sampled angles, indices into theta[p].ravel()
    has_sens    (P,) bool           the sample's sensitivity exists (its Hessian was usable)
    stats/iterations (P,) int64, stats/residual (P,) float64,
    stats/seconds (P,) float64, stats/warm (P,) bool, stats/start (P,) S9:
                                    the start whose equilibrium is kept: "skin",
                                    "neighbour" (the nearest pose of the earlier
                                    waves) or "predicted" (pipelines.warmstart)
    stats/sensitivity_seconds (P,) float64  the sensitivity's cost (NaN where none)
    stats/energy (P,) float64       total potential energy at that equilibrium
    stats/retried (P,) bool         the first start did not converge; the other won
    stats/compared (P,) bool        also solved from the skin ([poses] compare_every)
    stats/other_energy (P,) float64 that solve's energy (NaN where not compared)
    stats/multi_equilibrium (P,) bool  it reached a different equilibrium
    /surface    F (k, 3) int64 into the n nodes, source (n,) int64 character
                vertex of each node (-1 on caps), uv (u, 2) float64,
                face_uv (k, 3) int64 into uv
    /failed     theta (q, b, 3), sample_id (q,), stats/* for unconverged solves
    /selection  ([poses] select = "active") per selected wave: trained_on, candidates
                (w,) int64, seconds (w,) float64 (the ensemble's training and prediction)

Chunks are one sample along P (``(1, n, 3)``): trainers read random poses.
No compression: float positions compress little and it slows random reads.

``OUT/<scene>/dynamics.h5``::

    attrs     as above with schema "fleshforge.dynamics/1", fps, substeps
    /<motion>/theta   (F, b, 3) float64   pose per frame
    /<motion>/t       (F,) float64        seconds
    /<motion>/x_skin  (F, n, 3) float32   skinned surface nodes
    /<motion>/x_D     (F, n, 3) float32   backward-Euler surface nodes
    /<motion>/root_translation (F, 3) float64
    /<motion>/stats/iterations, residual, seconds (F,), converged (F,) bool
    /surface    as above

Dynamics frames are chunked ``(1, n, 3)`` too (the spring fit reads frames).
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np

from tetmesh.io import atomic_savez, atomic_write_text, locked, publish, temporary  # noqa: F401

QUASISTATIC_SCHEMA = "fleshforge.quasistatic/1"
DYNAMICS_SCHEMA = "fleshforge.dynamics/1"


class StoreError(ValueError):
    """A stored file that cannot be used; the message says how to recover."""


class SampleStore:
    """Per-sample files of one stage: ``root/samples``, ``root/failed``, ``root/corrupt``.

    A sample is a dict of arrays plus a JSON-able ``stats`` dict; it is stored
    with its key so a file renamed or copied by hand cannot pass for another.
    """

    def __init__(self, root: Path):
        self.root = Path(root)
        self.corrupted: list[str] = []

    def path(self, key: str, failed: bool = False) -> Path:
        return self.root / ("failed" if failed else "samples") / f"{key}.npz"

    def save(self, key: str, arrays: dict, stats: dict, failed: bool = False) -> Path:
        """Store one finished sample atomically (``failed`` for unconverged solves)."""
        return atomic_savez(self.path(key, failed), key=np.str_(key),
                            stats=np.str_(json.dumps(stats, sort_keys=True, default=float)), **arrays)

    def load(self, key: str, failed: bool = False) -> dict | None:
        """The stored sample (arrays + ``stats`` dict), or None if missing or corrupt.

        A corrupt file is moved to ``root/corrupt/`` (kept for inspection) and
        listed in ``self.corrupted``; the caller recomputes the sample.
        """
        p = self.path(key, failed)
        if not p.exists():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                out = {k: z[k] for k in z.files}
            if str(out.pop("key")) != key:
                raise StoreError(f"{p} holds another sample's key")
            out["stats"] = json.loads(str(out["stats"]))
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError):
            self._quarantine(p)
            return None
        return out

    def _quarantine(self, p: Path) -> None:
        d = self.root / "corrupt"
        d.mkdir(parents=True, exist_ok=True)
        shutil.move(str(p), str(d / p.name))
        self.corrupted.append(p.stem)

    def has(self, key: str) -> str | None:
        """"done", "failed" or None: what is on disk for ``key`` (not read)."""
        if self.path(key).exists():
            return "done"
        if self.path(key, failed=True).exists():
            return "failed"
        return None

    def stored_keys(self, failed: bool = False) -> set[str]:
        d = self.root / ("failed" if failed else "samples")
        return {p.stem for p in d.glob("*.npz")} if d.exists() else set()


def _settings_attrs(scene) -> dict:
    """One HDF5 attribute per scene setting ("material.youngs": 30000.0 ...)."""
    out = {}
    for table, vals in scene.to_dict().items():
        if not isinstance(vals, dict):
            continue
        for k, v in vals.items():
            out[f"{table}.{k}"] = json.dumps(v) if isinstance(v, (list, tuple)) else v
    return out


def common_attrs(scene, model, schema: str, code: str, scene_hash: str) -> dict:
    """Attributes every published file carries (scene, rig, code, settings)."""
    a = {"scene": scene.name, "rig": scene.character.rig,
         "bones": json.dumps(list(model.skeleton.names)),
         "joints": json.dumps(list(scene.poses.joints)),
         "surface_vertices": int(model.mesh.n_surface), "code_version": code,
         "scene_hash": scene_hash, "mesh_key": str(model.key), "schema": schema,
         "settings": json.dumps(scene.to_dict(), sort_keys=True)}
    a.update(_settings_attrs(scene))
    return a


def _dataset(g, name: str, a: np.ndarray, dtype, chunk_first: bool = True):
    a = np.asarray(a, dtype)
    if not len(a) or a.ndim == 0:
        return g.create_dataset(name, data=a)
    chunks = (1,) + a.shape[1:] if (chunk_first and a.ndim >= 2) else a.shape
    return g.create_dataset(name, data=a, chunks=chunks, fletcher32=True)


def _digest(f) -> str:
    """sha256 over every dataset of an open file (name, shape, dtype, bytes), in name order."""
    import hashlib

    import h5py
    h = hashlib.sha256()
    names = []
    f.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
    for n in sorted(names):
        a = f[n][()]
        h.update(f"{n}|{a.shape}|{a.dtype.str}|".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:32]


def write_h5(path: Path, attrs: dict, groups: dict[str, dict[str, tuple[np.ndarray, type]]]) -> Path:
    """Write an HDF5 file atomically, every chunk checksummed, the content digest in ``digest``.

    Parameters
    ----------
    attrs : root attributes.
    groups : {group path ("" = root): {name: (array, dtype)}}; arrays with
        ndim >= 2 are chunked one row (sample / frame) per chunk.
    """
    import h5py
    path = Path(path)
    fd, tmp = temporary(path)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs.update(attrs)
            for gname, items in groups.items():
                g = f.require_group(gname) if gname else f
                for name, (a, dtype) in items.items():
                    _dataset(g, name, a, dtype)
            f.flush()
            f.attrs["digest"] = _digest(f)
        publish(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def verify_h5(path: Path) -> str | None:
    """None when a published file reads back whole (every chunk's checksum, the ``digest``
    attribute), else what is wrong, in a few words."""
    try:
        with open_h5(path) as f:
            want = f.attrs.get("digest")
            if want is None:
                return "no content digest (written before checksums)"
            if _digest(f) != str(want):
                return "content digest mismatch"
    except StoreError as e:
        return str(e).split(" (")[0]
    except (OSError, RuntimeError, KeyError, ValueError) as e:
        return f"checksum error: {type(e).__name__}: {str(e)[:120]}"
    return None


@contextlib.contextmanager
def stage_lock(d: Path, stage: str):
    """Hold ``d`` for one stage run (``tetmesh.io.locked``): a second run on the same output
    directory stops with a message naming the first instead of destroying its work. Temporary
    files left by a killed run (``.<name>.*.tmp``) are removed once the lock is held."""
    with locked(d, f"fleshforge {stage}") as lock:
        for tmp in [*Path(d).glob(".*.tmp"), *Path(d).glob("*/*/.*.tmp")]:
            tmp.unlink(missing_ok=True)
        yield lock


def claim_output(d: Path, scene) -> None:
    """Keep ``d`` for the scene file that first wrote it (``d/scene.source``): another file with
    the same ``name`` would overwrite its results. Scenes built in memory (no file) are not
    checked."""
    src = getattr(scene, "path", "")
    if not src:
        return
    src = str(Path(src).resolve())
    mark = Path(d) / "scene.source"
    try:
        held = mark.read_text().strip()
    except OSError:
        held = ""
    if held and held != src:
        raise StoreError(f"scene file {src} is named '{scene.name}', but {d} holds the results of {held}: "
                         f"give it its own `name = ...`, or run it with another --out")
    if not held:
        atomic_write_text(mark, src + "\n")


def open_h5(path: Path):
    """Open a published file read-only; a damaged file is a ``StoreError`` saying how to rebuild."""
    import h5py
    path = Path(path)
    if not path.exists():
        raise StoreError(f"no file {path}: run the stage (e.g. `make dataset`) first")
    try:
        f = h5py.File(path, "r")
        dict(f.attrs)          # touch the metadata so truncation shows here
        list(f.keys())
    except (OSError, RuntimeError, KeyError) as e:
        raise StoreError(f"{path} is corrupted or truncated ({e.__class__.__name__}: {e}); delete it and "
                         f"rerun the stage: it is reassembled from the per-sample store without new solves") from None
    return f


def h5_attr(path: Path, name: str) -> str | None:
    """One root attribute of a published file, or None if the file is missing/unreadable."""
    try:
        with open_h5(path) as f:
            v = f.attrs.get(name)
    except StoreError:
        return None
    return v.decode() if isinstance(v, bytes) else (None if v is None else str(v))
