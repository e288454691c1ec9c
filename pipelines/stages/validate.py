"""Check a scene's published files: schema, shapes, finiteness, checksums, convergence, settings."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipelines import manifest
from pipelines.stages.common import ValidationReport
from pipelines.store import DYNAMICS_SCHEMA, QUASISTATIC_SCHEMA, StoreError, open_h5, verify_h5

_QS_SHAPES = {"theta": ("b", 3), "x_skin": ("n", 3), "x_qs": ("n", 3), "d_local": ("n", 3),
              "A_rot": ("n", 3, 3), "x_qs_volume": ("N", 3), "converged": (), "sample_id": ()}
_QS_STATS = ("iterations", "residual", "seconds", "warm", "start")


def _finite_rows(a: np.ndarray) -> np.ndarray:
    """Indices of the rows (first axis) of ``a`` with a non-finite value."""
    return np.flatnonzero(~np.isfinite(a.reshape(len(a), -1)).all(axis=1))


def _check_qs(f, problems: list, name: str) -> None:
    fix = f"rerun `fleshforge dataset --scene {f.attrs.get('scene', '?')}` to repair"
    for a in ("scene", "rig", "bones", "surface_vertices", "code_version", "scene_hash", "schema"):
        if a not in f.attrs:
            problems.append(f"{name}: attribute '{a}' missing ({fix})")
    for k in [*_QS_SHAPES, "surface/F", "surface/uv", "surface/face_uv", "surface/source",
              *(f"stats/{s}" for s in _QS_STATS)]:
        if k not in f:
            problems.append(f"{name}: dataset '{k}' missing ({fix})")
    if problems:
        return
    sizes = {"b": len(json.loads(f.attrs["bones"])), "n": int(f.attrs["surface_vertices"])}
    P = len(f["theta"])
    if P == 0:
        problems.append(f"{name}: no samples (an empty dataset: give the scene [poses] random > 0 or "
                        f"motions, then {fix})")
        return
    sizes["N"] = f["x_qs_volume"].shape[1] if f["x_qs_volume"].ndim == 3 else -1
    for k, shp in _QS_SHAPES.items():
        want = (P,) + tuple(sizes.get(s, s) for s in shp)
        if f[k].shape != want:
            problems.append(f"{name}: {k} has shape {f[k].shape}, expected {want}")
    for k in ("theta", "x_skin", "x_qs", "d_local", "A_rot", "x_qs_volume", "stats/residual"):
        bad = _finite_rows(f[k][()])
        if len(bad):
            problems.append(f"{name}: non-finite {k} in samples {bad[:5].tolist()} ({fix})")
    for k in ("stats/iterations", "stats/seconds", "stats/warm", "stats/start"):
        if f[k].shape != (P,):
            problems.append(f"{name}: {k} has shape {f[k].shape}, expected ({P},) ({fix})")
    if (f["stats/iterations"][()] < 0).any() or (f["stats/seconds"][()] < 0).any():
        problems.append(f"{name}: negative stats/iterations or stats/seconds ({fix})")
    if "dd_local" in f:
        _check_sensitivity(f, problems, name, P, sizes["n"], fix)
    R = f["A_rot"][()].astype(np.float64)
    orth = np.abs(np.einsum("pnji,pnjk->pnik", R, R) - np.eye(3)).max(axis=(1, 2, 3))
    if (orth > 1e-4).any():
        problems.append(f"{name}: A_rot is not a rotation in samples {np.flatnonzero(orth > 1e-4)[:5].tolist()} ({fix})")
    conv = f["converged"][()]
    if not conv.all():
        problems.append(f"{name}: {int((~conv).sum())} unconverged samples stored as ground truth")
    sid = f["sample_id"][()]
    if len(np.unique(sid)) != len(sid):
        problems.append(f"{name}: duplicate sample ids")
    F = f["surface/F"][()]
    if F.size and (F.min() < 0 or F.max() >= sizes["n"]):
        problems.append(f"{name}: surface/F indexes outside the {sizes['n']} surface vertices")


def _check_sensitivity(f, problems: list, name: str, P: int, n: int, fix: str) -> None:
    k = f["sens_columns"].shape[0] if "sens_columns" in f else -1
    if "has_sens" not in f or k < 0 or f["has_sens"].shape != (P,) or f["dd_local"].shape != (P, k, n, 3):
        problems.append(f"{name}: dd_local / sens_columns / has_sens do not fit (P={P}, n={n}) ({fix})")
        return
    cols = f["sens_columns"][()]
    if len(cols) and (cols.min() < 0 or cols.max() >= f["theta"][0].size):
        problems.append(f"{name}: sens_columns outside theta's {f['theta'][0].size} angles ({fix})")
    bad = _finite_rows(f["dd_local"][()])
    if len(bad):
        problems.append(f"{name}: non-finite dd_local in samples {bad[:5].tolist()} ({fix})")


def _check_dyn(f, problems: list, name: str) -> None:
    n = int(f.attrs.get("surface_vertices", -1))
    for m in json.loads(f.attrs.get("motions", "[]")):
        if m not in f:
            problems.append(f"{name}: motion '{m}' missing (incomplete run: rerun `make dynamics`)")
            continue
        g = f[m]
        F = len(g["theta"])
        for k in ("x_D", "x_skin"):
            if g[k].shape != (F, n, 3):
                problems.append(f"{name}: {m}/{k} has shape {g[k].shape}, expected ({F}, {n}, 3)")
            elif not np.isfinite(g[k][()]).all():
                problems.append(f"{name}: non-finite {m}/{k}")
        if g["t"].shape != (F,):
            problems.append(f"{name}: {m}/t has shape {g['t'].shape}, expected ({F},)")
        if not g["stats/converged"][()].all():
            problems.append(f"{name}: {m} has unconverged frames")


def multi_equilibrium(f) -> tuple[int, int]:
    """(poses with another equilibrium from the other start, poses where it was tried) of an
    open ``quasistatic.h5``."""
    if "stats/multi_equilibrium" not in f:
        return 0, 0
    return int(f["stats/multi_equilibrium"][()].sum()), int(f["stats/compared"][()].sum())


def validate(scene, out: Path) -> ValidationReport:
    """Check the scene's published files: schema, shapes, finiteness of every array, checksums,
    convergence, and that they were written with the scene's current settings.

    A corrupted file is reported (with how to rebuild it) and the others are
    still checked. ``ok`` is False when there is any problem (the CLI exits 1).
    The message ends with one line counting the multi-equilibrium poses.
    """
    d = Path(out) / scene.name
    problems, checked, multi = [], [], (0, 0)
    files = {"quasistatic.h5": (_check_qs, QUASISTATIC_SCHEMA, "dataset"),
             "dynamics.h5": (_check_dyn, DYNAMICS_SCHEMA, "dynamics")}
    for fname, (check, schema, stage) in files.items():
        p = d / fname
        if not p.exists():
            if fname == "quasistatic.h5":
                problems.append(f"{p}: missing (run `fleshforge dataset --scene {scene.name}`)")
            continue
        checked.append(str(p))
        damage = verify_h5(p)
        if damage is not None:
            problems.append(f"{p}: damaged ({damage}); rerun `fleshforge {stage} --scene {scene.name}` "
                            f"to rewrite it from the per-sample store")
            continue
        try:
            with open_h5(p) as f:
                mine: list = []
                if str(f.attrs.get("schema", "")) != schema:
                    mine.append(f"{p}: schema {f.attrs.get('schema')!r}, expected {schema!r}")
                if str(f.attrs.get("scene", "")) != scene.name:
                    mine.append(f"{p}: written for scene {f.attrs.get('scene')!r}, not {scene.name!r}")
                if str(f.attrs.get("scene_hash", "")).startswith("incomplete:"):
                    mine.append(f"{p}: incomplete (an interrupted run); rerun the stage to resume")
                if "settings" in f.attrs:
                    stale = manifest.changes(json.loads(str(f.attrs["settings"])), scene.to_dict())
                    if stale:
                        mine.append(f"{p}: stale, written with other settings ({'; '.join(stale[:3])}); "
                                    f"rerun the stage")
                check(f, mine, str(p))
                if fname == "quasistatic.h5" and not mine:
                    multi = multi_equilibrium(f)
                problems += mine
        except StoreError as e:
            problems.append(str(e))
        except (OSError, KeyError, ValueError) as e:
            problems.append(f"{p}: unreadable ({type(e).__name__}: {e}); rerun the stage to rewrite it")
    ok = not problems
    msg = (f"{scene.name}: {len(checked)} file(s) valid" if ok else
           f"{scene.name}: {len(problems)} problem(s):\n  " + "\n  ".join(problems))
    msg += (f"\n{scene.name}: multi-equilibrium poses: {multi[0]} of {multi[1]} solved from both starts")
    return ValidationReport(ok, tuple(problems), tuple(checked), msg, multi_equilibrium=multi[0])
