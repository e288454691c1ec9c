"""Benchmark of the spring layer: runtime update, accuracy, fitter speed, charts.

    python3 bench/springs.py [--json] [--quick]

Prints a table; with --json the last stdout line is one JSON object. Charts go
to out/springs/ (error vs cost per frame; stability at a large step).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

from springs.closed_form import simulate  # noqa: E402
from springs.cubic import cubic_target  # noqa: E402
from springs.fit import AdamSettings, adam, fit_problem, grid_guess, lm  # noqa: E402
from springs.integrators import METHODS, integrate  # noqa: E402
from springs.plots import error_vs_cost_png, stability_png  # noqa: E402
from springs.runtime import FrameStepper, run  # noqa: E402

VERTICES = 13380          # MakeHuman body surface vertex count (the anny body)
DT = 1.0 / 30.0


def copy_bandwidth(nbytes: int = 256 * 2 ** 20, repeats: int = 7) -> float:
    """Bytes per second moved by a numpy copy of nbytes (read + write counted)."""
    src = np.ones(nbytes // 8)
    dst = np.empty_like(src)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        times.append(time.perf_counter() - t0)
    return 2.0 * src.nbytes / float(np.median(times))


def motion(N: int, n: int, seed: int) -> np.ndarray:
    """(N, n, 3) smooth random vertex motion around a body-sized cloud [m]."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) * DT
    amp = rng.uniform(0.01, 0.08, (n, 3))
    fr = rng.uniform(0.5, 3.0, (n, 3))
    ph = rng.uniform(0, 2 * np.pi, (n, 3))
    base = rng.uniform([-0.3, 0.0, -0.15], [0.3, 1.7, 0.15], (n, 3))
    return base + amp * np.sin(2 * np.pi * fr * t[:, None, None] + ph)


def random_params(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    ks = np.exp(rng.uniform(np.log(30.0), np.log(3000.0), n))
    kd = np.exp(rng.uniform(np.log(1.0), np.log(100.0), n))
    return ks, kd


def ivp_positions(ks, kd, target, x0, v0) -> np.ndarray:
    """solve_ivp (DOP853, rtol 1e-12) interval by interval, (N, n, 3)."""
    n = target.n_vertices
    ksc, kdc = ks[:, None], kd[:, None]
    y = np.concatenate([x0.ravel(), v0.ravel()])
    out = [x0.copy()]
    for i in range(target.n_samples - 1):
        q, a, b, c = target.q[i], target.a[i], target.b[i], target.c[i]

        def rhs(t, y):
            x, v = y[:3 * n].reshape(n, 3), y[3 * n:].reshape(n, 3)
            s = t / DT
            xt = ((q * s + a) * s + b) * s + c
            vt = ((3 * q * s + 2 * a) * s + b) / DT
            return np.concatenate([v.ravel(), (ksc * (xt - x) + kdc * (vt - v)).ravel()])

        y = solve_ivp(rhs, (0.0, DT), y, method="DOP853", rtol=1e-12, atol=1e-14).y[:, -1]
        out.append(y[:3 * n].reshape(n, 3))
    return np.array(out)


def frame_times(stepper: FrameStepper, frames: np.ndarray, repeats: int, numpy_path=False):
    """Median seconds of one advance, streaming through distinct sample frames."""
    x = frames[1].copy()
    v = np.zeros_like(x)
    step = stepper.advance_numpy if numpy_path else stepper.advance
    step(x, v, frames[0], frames[1], frames[2], frames[3])       # warm-up / JIT
    ts = []
    F = frames.shape[0]
    for k in range(repeats):
        i = k % (F - 3)
        t0 = time.perf_counter()
        step(x, v, frames[i], frames[i + 1], frames[i + 2], frames[i + 3])
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def runtime_section(res: dict, quick: bool) -> None:
    n = VERTICES
    ks, kd = random_params(n, 1)
    bw = copy_bandwidth()
    res["copy_bandwidth_GBps"] = bw / 1e9
    # the same copy at the update's own working-set size (cache-resident: a tighter bound)
    st_bytes = FrameStepper(ks[:2], kd[:2], DT).bytes_per_frame() // 2 * n
    bw_small = copy_bandwidth(st_bytes // 2, repeats=51)
    res["copy_bandwidth_working_set_GBps"] = bw_small / 1e9
    frames = motion(64, n, 2)                       # 64 distinct frames = 19 MB, beyond cache
    st = FrameStepper(ks, kd, DT)
    reps = 200 if quick else 1000
    t_stream = frame_times(st, frames, reps)
    hot = np.ascontiguousarray(frames[:4])           # same four frames each time: in cache
    t_hot = frame_times(st, hot, reps)
    t_np = frame_times(st, frames, reps // 4, numpy_path=True)
    st32 = FrameStepper(ks, kd, DT, np.float32)
    t_32 = frame_times(st32, frames.astype(np.float32), reps)
    bound = st.bytes_per_frame() / bw
    res.update(vertices=n, ms_per_frame=t_stream * 1e3, bound_ms_per_frame=bound * 1e3,
               ratio_to_bound=t_stream / bound, ms_per_frame_in_cache=t_hot * 1e3,
               ms_per_frame_numpy=t_np * 1e3, ms_per_frame_float32=t_32 * 1e3,
               bound_ms_per_frame_float32=st32.bytes_per_frame() / bw * 1e3,
               bytes_per_frame=st.bytes_per_frame(),
               ratio_to_working_set_bound=t_stream / (st.bytes_per_frame() / bw_small))
    # accuracy of the fast path against solve_ivp on a subset (all regimes, incl. critical)
    m = 24
    sub = motion(40, m, 3)
    ks_s, kd_s = random_params(m, 4)
    kd_s[:4] = np.sqrt(4 * ks_s[:4])                 # exactly critical
    kd_s[4:8] = np.sqrt(4 * ks_s[4:8] * (1 + np.array([1e-10, -1e-10, 1e-6, -1e-6])))
    target = cubic_target(sub, DT)
    x0, v0 = sub[0], target.b[0] / DT
    ref = ivp_positions(ks_s, kd_s, target, x0, v0)
    fast = run(FrameStepper(ks_s, kd_s, DT), sub, x0, v0).x
    res["max_rel_err_vs_ivp"] = float(np.abs(fast - ref).max() / np.abs(ref).max())
    res["max_abs_err_vs_ivp_m"] = float(np.abs(fast - ref).max())


def fit_section(res: dict, quick: bool) -> None:
    n, N = (500, 60) if quick else (2000, 60)
    noise = 1e-6
    x_net = motion(N, n, 5)
    ks, kd = random_params(n, 6)
    rng = np.random.default_rng(7)
    x_D = simulate(ks, kd, cubic_target(x_net, DT)).x + noise * rng.normal(size=(N, n, 3))
    problem = fit_problem(x_net, x_D, DT)
    t0 = time.perf_counter()
    init = grid_guess(problem)
    res["grid_guess_s"] = time.perf_counter() - t0
    theta0 = np.stack([np.log(init.ks), np.log(init.kd)], axis=1)
    r_lm = lm(problem, theta0)
    goal = r_lm.loss * (1.0 + 1e-3)
    k = int(np.argmax(r_lm.loss_history <= goal))
    fit_s = float(r_lm.time_history[k])
    cap = 120.0 if quick else 900.0
    r_adam = adam(problem, theta0, AdamSettings(target_loss=goal, max_iter=100000,
                                                max_seconds=cap))
    res.update(fit_vertices=n, fit_frames=N, fit_noise_m=noise, fit_s=fit_s,
               fit_lm_converged_s=r_lm.seconds, lm_iterations=r_lm.iterations,
               lm_loss=r_lm.loss, adam_s=r_adam.seconds, adam_iterations=r_adam.iterations,
               adam_loss=r_adam.loss, adam_reached_loss=r_adam.converged,
               adam_cap_s=cap, fit_speedup=r_adam.seconds / fit_s,
               lm_median_rel_err_ks=float(np.median(np.abs(r_lm.params.ks / ks - 1))),
               lm_median_rel_err_kd=float(np.median(np.abs(r_lm.params.kd / kd - 1))))


def charts(res: dict, out: Path, quick: bool) -> list[Path]:
    n, N = (100, 31) if quick else (400, 31)
    x_net = motion(N, n, 8)
    rng = np.random.default_rng(9)
    ks = np.exp(rng.uniform(np.log(100), np.log(2000), n))
    kd = np.exp(rng.uniform(np.log(1), np.log(40), n))
    target = cubic_target(x_net, DT)
    x0, v0 = x_net[0], target.b[0] / DT
    ref = ivp_positions(ks, kd, target, x0, v0)

    def cost(fn, reps=3):
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            out_ = fn()
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts)) / (N - 1) * 1e3, out_

    series = {}
    st = FrameStepper(ks, kd, DT)
    c, tf = cost(lambda: run(st, x_net, x0, v0))
    series["closed form (runtime fast path)"] = ([c], [np.abs(tf.x - ref).max()])
    c, tr = cost(lambda: simulate(ks, kd, target, x0, v0))
    series["closed form (numpy reference)"] = ([c], [np.abs(tr.x - ref).max()])
    subs = [1, 2, 4, 8, 16, 32] if quick else [1, 2, 4, 8, 16, 32, 64]
    for method in METHODS:
        cs, es = [], []
        for m in subs:
            c, tr = cost(lambda: integrate(method, ks, kd, target, m, x0, v0))
            cs.append(c)
            es.append(np.abs(tr.x - ref).max())
        series[method.replace("_", " ")] = (cs, es, [f"h=Δt/{m}" for m in subs])
    res["chart_vertices"] = n
    res["chart_errors"] = {k: [float(e) for e in v[1]] for k, v in series.items()}
    p1 = error_vs_cost_png(out / "error_vs_cost.png", series,
                           title=f"Error vs cost per frame ({n} vertices, Δt=1/30 s)")
    # stability at ωh = 3.16: one stiff, lightly damped vertex, one step per frame
    big_dt = 0.1
    xs = motion(30, 1, 10)
    tgt = cubic_target(xs, big_dt)
    ks1, kd1 = 1000.0, 0.5
    x01 = xs[0] + 0.01
    exact = simulate(ks1, kd1, tgt, x01)
    v01 = tgt.b[0] / big_dt
    n1 = tgt.n_vertices
    ksc, kdc = np.full((n1, 1), ks1), np.full((n1, 1), kd1)
    y = np.concatenate([x01.ravel(), v01.ravel()])
    ivp = [x01.copy()]
    for i in range(tgt.n_samples - 1):
        q, a, b, cc = tgt.q[i], tgt.a[i], tgt.b[i], tgt.c[i]

        def rhs(t, y):
            x, v = y[:3].reshape(1, 3), y[3:].reshape(1, 3)
            s = t / big_dt
            xt = ((q * s + a) * s + b) * s + cc
            vt = ((3 * q * s + 2 * a) * s + b) / big_dt
            return np.concatenate([v.ravel(), (ksc * (xt - x) + kdc * (vt - v)).ravel()])

        y = solve_ivp(rhs, (0.0, big_dt), y, method="DOP853", rtol=1e-12, atol=1e-14).y[:, -1]
        ivp.append(y[:3].reshape(1, 3))
    ivp = np.array(ivp)
    res["stability_omega_h"] = float(np.sqrt(ks1) * big_dt)
    res["stability_closed_form_rel_err_vs_ivp"] = float(
        np.abs(exact.x - ivp).max() / np.abs(ivp).max())
    curves = {}
    for method in ("explicit_euler", "symplectic_euler", "backward_euler"):
        tr = integrate(method, ks1, kd1, tgt, 1, x01)
        curves[method.replace("_", " ") + " (h=Δt)"] = tr.x[:, 0, 0]
        res[f"stability_{method}_final_dev_m"] = float(np.abs(tr.x[-1] - exact.x[-1]).max())
    p2 = stability_png(out / "stability.png", tgt.times, exact.x[:, 0, 0], curves,
                       title=f"ks={ks1:g}, kd={kd1:g}, h=Δt={big_dt} s "
                             f"(ωh={np.sqrt(ks1) * big_dt:.2f})")
    return [p1, p2]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="last line: one JSON object")
    ap.add_argument("--quick", action="store_true", help="smaller sizes (smoke run)")
    ap.add_argument("--out", default=str(ROOT / "out" / "springs"))
    args = ap.parse_args(argv)
    res: dict = {}
    runtime_section(res, args.quick)
    paths = charts(res, Path(args.out), args.quick)
    fit_section(res, args.quick)
    res["charts"] = [str(p) for p in paths]
    width = max(len(k) for k in res)
    for k, v in res.items():
        if k in ("chart_errors", "charts"):
            continue
        print(f"{k:<{width}}  {v:.4g}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    for p in paths:
        print(f"chart: {p}")
    if args.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
