"""Quasistatic dataset generation throughput and the value of warm starts.

    python3 bench/dataset.py [--scene arm] [--poses 200] [--workers 2] [--cold 12] [--frames 4] [--json]

1. Runs ``pipelines.stages.dataset`` on ``--poses`` seeded random poses of the
   scene (its own joints and limits) with ``--workers`` local Dask workers, in
   a fresh per-sample store (the scene model is built once and reused):
   ``poses_per_hour`` = solved poses / wall time of the stage (cluster start
   included), ``failed`` = poses whose solve did not converge.
2. Pairs the run against cold solves of the same poses: ``--cold`` poses evenly
   spread over the run's solve order (whatever start the run gave them: the skin
   or the task's previous pose in the first wave, a prediction from all poses
   solved before in later waves, ``pipelines.warmstart``) are
   solved again from the skinned positions, so ``warm_start_iter_ratio =
   newton_iters_warm / newton_iters_cold`` compares Newton iterations on
   identical poses (goal <= 0.5); ``warm_start_time_ratio`` the same for seconds.
   ``starts`` counts the run's starts by kind.
3. The same comparison on ``--frames`` consecutive frames (30 fps) of the
   ``jumping_jacks`` keyframed motion, where neighbours are close: keys
   ``motion_iters_cold``, ``motion_iters_warm``, ``motion_warm_ratio``.
4. Ground truth you can trust: the same dataset run again in a subprocess in another
   directory, killed with SIGKILL once a third of its samples are stored, then resumed here;
   ``resume_max_diff`` is the largest difference of any array of the resumed file from the
   first run's (must be 0), ``resume_killed_at`` the samples stored at the kill. With
   ``--compare-every n`` about one pose in n is also solved from the skin:
   ``multi_equilibrium`` counts those that reached a different equilibrium (of ``compared``).

Each solve takes seconds to minutes, so each number is from one run (no
median of repeats); the machine is shared, so ``poses_per_hour`` is noisy.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import h5py
import numpy as np

from pipelines import poses, samples, stages
from pipelines.tasks import warm_start
from pipelines.warmstart import solve_order
from tetmesh.scene import load


REPO = Path(__file__).resolve().parent.parent
KILLED_RUN = """
import dataclasses, sys
sys.path.insert(0, {repo!r})
from pathlib import Path
from pipelines import stages
from tetmesh.scene import load
sc = load({scene!r})
sc = dataclasses.replace(sc, poses=dataclasses.replace(sc.poses, random={poses}, motions=(), compare_every={compare}))
stages.dataset(sc, Path({out!r}), workers={workers}, progress=False)
"""
# arrays of the published file compared after the kill and resume (timings differ by nature)
COMPARED = ("theta", "x_skin", "x_qs", "d_local", "A_rot", "x_qs_volume", "sample_id", "stats/iterations",
            "stats/residual", "stats/energy", "stats/multi_equilibrium", "failed/sample_id")


def _scene(name: str, n: int, compare_every: int = 0):
    sc = load(name)
    return dataclasses.replace(sc, poses=dataclasses.replace(sc.poses, random=n, motions=(),
                                                             compare_every=compare_every))


def resume_check(a, sc, ref: Path) -> dict:
    """Run the dataset of ``sc`` again in ``OUT/resume`` in a subprocess, SIGKILL it once a third
    of the samples are stored, resume it here, and compare every array with ``ref``."""
    root = (a.out / "resume").resolve()      # the subprocess runs in root: an absolute --out
    shutil.rmtree(root, ignore_errors=True)
    d = root / sc.name
    d.mkdir(parents=True)
    for f in (a.out / sc.name).glob("*.npz"):       # the built model: no rebuild in the rerun
        shutil.copy(f, d / f.name)
    code = KILLED_RUN.format(repo=str(REPO), scene=a.scene, poses=a.poses, compare=a.compare_every,
                             out=str(root), workers=a.workers)
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=root, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    samples = d / "quasistatic" / "samples"
    target = max(1, a.poses // 3)
    while (len(list(samples.glob("*.npz"))) if samples.exists() else 0) < target and proc.poll() is None:
        time.sleep(0.05)
    if proc.poll() is not None:
        raise RuntimeError(f"the run to kill ended first (exit {proc.returncode}); run its code by hand:\n{code}")
    os.killpg(proc.pid, signal.SIGKILL)          # the driver, its scheduler and workers
    proc.wait()
    killed_at = len(list(samples.glob("*.npz"))) if samples.exists() else 0
    rep = stages.dataset(sc, root, workers=a.workers, progress=False)
    diff = 0.0
    with h5py.File(rep.path, "r") as f, h5py.File(ref, "r") as g:
        for k in COMPARED:
            x, y = f[k][()], g[k][()]
            if x.shape != y.shape:
                return {"resume_max_diff": float("inf"), "resume_killed_at": killed_at}
            if x.size:
                diff = max(diff, float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64)))))
        same_start = bool(np.array_equal(f["stats/start"][()], g["stats/start"][()]))
    return {"resume_max_diff": diff, "resume_killed_at": killed_at, "resume_same_starts": same_start,
            "resume_computed": int(rep.computed)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # 200 poses: the predictor needs a few dozen solved poses in 6-D before its starts beat the
    # neighbour's, and the run has to be long past that to show the warm/cold ratio
    ap.add_argument("--scene", default="arm")
    ap.add_argument("--poses", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cold", type=int, default=24, help="poses of the run re-solved cold for the pairing")
    ap.add_argument("--frames", type=int, default=4, help="jumping_jacks frames for the motion pairing (0: skip)")
    ap.add_argument("--compare-every", type=int, default=8,
                    help="also solve about one pose in n from the skin (multi_equilibrium; 0: none)")
    ap.add_argument("--no-resume", action="store_true", help="skip the kill-and-resume comparison")
    ap.add_argument("--out", type=Path, default=Path("out/bench_dataset"))
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)

    sc = _scene(a.scene, a.poses, a.compare_every)
    store = a.out / sc.name / "quasistatic"
    shutil.rmtree(store, ignore_errors=True)
    (a.out / sc.name / "quasistatic.h5").unlink(missing_ok=True)
    model = samples.load_model(sc, a.out)            # built once (or loaded) before timing
    t0 = time.perf_counter()
    rep = stages.dataset(sc, a.out, workers=a.workers, progress=not a.json)
    wall = time.perf_counter() - t0
    with h5py.File(rep.path, "r") as f:
        it, warm, sid = f["stats/iterations"][()], f["stats/warm"][()], f["sample_id"][()]
        secs, start = f["stats/seconds"][()], f["stats/start"][()].astype(str)
        multi, compared = int(f["stats/multi_equilibrium"][()].sum()), int(f["stats/compared"][()].sum())
    # pairing: re-solve cold poses spread evenly over the run (whatever start the run gave
    # them, so this measures the policy); same pose, same solver, only the start differs
    thetas = poses.training_poses(sc, model.skeleton, accept=stages.pose_filter(sc, model))
    done = {int(s): k for k, s in enumerate(sid)}
    # stratified over the run's solve order (pipelines.stages._quasistatic_waves: inside out),
    # so each wave is paired in proportion to its size (a random order, e.g. by sample id, makes
    # the ratio depend on which poses the draw happens to pick)
    run_order = [int(i) for i in solve_order(thetas) if int(i) in done]
    pairs = [run_order[int(k)] for k in np.unique(np.linspace(0, len(run_order) - 1,
                                                             min(a.cold, len(run_order))).round())]
    cold_it, warm_it, cold_s, warm_s = [], [], [], []
    for s in pairs:
        _, st = samples.solve_pose(model, thetas[s])
        cold_it.append(st["iterations"])
        cold_s.append(st["seconds"])
        warm_it.append(int(it[done[s]]))
        warm_s.append(float(secs[done[s]]))
    out = {"scene": sc.name, "poses": int(rep.computed), "failed": int(rep.failed),
           "workers": a.workers, "tets": int(model.mesh.n_tets), "nodes": int(model.mesh.n_nodes),
           "seconds": round(wall, 1), "poses_per_hour": round(3600 * rep.computed / wall, 1),
           "newton_iters_cold": float(np.mean(cold_it)) if cold_it else None,
           "newton_iters_warm": float(np.mean(warm_it)) if warm_it else None,
           "paired_poses": len(pairs),
           "starts": {k: int((start == k).sum()) for k in ("skin", "neighbour", "predicted")},
           "paired_starts": [str(start[done[s]]) for s in pairs],
           "paired_iters": [[int(c), int(w)] for c, w in zip(cold_it, warm_it)],
           "run_iters_mean_all": float(it.mean()) if len(it) else None,
           "run_warm_share": float(warm.mean()) if len(warm) else None,
           "multi_equilibrium": multi, "compared": compared,
           "timing": "one run per number (each solve takes seconds to minutes)"}
    with h5py.File(rep.path, "r") as f:
        out["solve_s_median"] = float(np.median(f["stats/seconds"][()])) if len(f["stats/seconds"]) else None
    out["warm_start_iter_ratio"] = (round(out["newton_iters_warm"] / out["newton_iters_cold"], 3)
                                    if cold_it and out["newton_iters_cold"] else None)
    # seconds: the run's solves shared the box with another worker, the cold ones ran alone
    out["warm_start_time_ratio"] = round(float(np.sum(warm_s) / np.sum(cold_s)), 3) if cold_s else None
    if a.frames > 0:
        m = poses.motion("jumping_jacks", model.skeleton, fps=30.0, seconds=a.frames / 30.0) \
            if "upperarm_l" in model.skeleton.names else poses.sweep(model.skeleton, 30.0, a.frames / 30.0)
        sol: dict = {}
        mc, mw = [], []
        for i, th in enumerate(m.theta):
            x, s_c = samples.solve_pose(model, th)
            sol[i] = x
            mc.append(s_c["iterations"])
            if i:
                _, s_w = samples.solve_pose(model, th, warm_start(model, th, m.theta[i - 1], sol[i - 1]))
                mw.append(s_w["iterations"])
        out["motion"] = m.name
        out["motion_iters_cold"] = float(np.mean(mc[1:])) if len(mc) > 1 else None
        out["motion_iters_warm"] = float(np.mean(mw)) if mw else None
        out["motion_warm_ratio"] = (round(out["motion_iters_warm"] / out["motion_iters_cold"], 3)
                                    if mw and out["motion_iters_cold"] else None)
    if not a.no_resume:
        out.update(resume_check(a, sc, rep.path))
    print(f"{'key':<24}value")
    for k, v in out.items():
        print(f"{k:<24}{v}")
    if a.json:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
