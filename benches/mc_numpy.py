"""The numpy Monte Carlo a user would write instead of driftcast's engine (spec §1, §6).

Same model and sizes as examples/mc_bench.rs: KITTI 2011_10_03_drive_0027 steps (same ad-hoc
reading), the paper's sigmas (0.01 m, 0.0005 rad, 0.005 rad), Gaussian noise, R runs,
vectorised over runs with a loop over steps, and per step the mean of e_x, e_y and the unbiased
var_x, var_y, cov_xy across runs (report_every = 1). Prints sample-steps/s (run x step).

Usage: mc_numpy.py [runs=20000] [oxts_dir]
"""

import os
import sys
import time

import numpy as np

DEFAULT_OXTS = "../shared/data/kitti-oxts/2011_10_03_drive_0027_sync/oxts"


def seconds_of_day(line):
    h, m, s = line.split()[1].split(":")
    return 3600 * float(h) + 60 * float(m) + float(s)


def read_kitti_steps(d):
    with open(os.path.join(d, "timestamps.txt")) as f:
        stamps = np.array([seconds_of_day(l) for l in f if l.strip()])
    frames = np.array([np.loadtxt(os.path.join(d, "data", f"{i:010d}.txt")) for i in range(len(stamps))])
    yaw, vf, vl = frames[:, 5], frames[:, 8], frames[:, 9]
    dt = np.diff(stamps)
    dyaw = np.diff(yaw)
    v = np.hypot(vf[1:], vl[1:]) * dt
    theta = np.arctan2(np.sin(dyaw), np.cos(dyaw))
    beta = np.arctan2(vl[1:], vf[1:])
    return v, theta, beta, yaw[0]


def monte_carlo(v, theta, beta, psi0, runs, sv, st, sb, seed=2027):
    rng = np.random.default_rng(seed)
    n = len(v)
    psi_true = psi0 + np.cumsum(theta)
    course_true = psi_true + beta
    x_true = np.cumsum(v * np.cos(course_true))
    y_true = np.cumsum(v * np.sin(course_true))
    psi = np.full(runs, psi0)
    x = np.zeros(runs)
    y = np.zeros(runs)
    out = np.empty((n, 5))
    for i in range(n):
        z = rng.standard_normal((3, runs))
        psi += theta[i] + st * z[1]
        course = psi + (beta[i] + sb * z[2])
        vm = v[i] + sv * z[0]
        x += vm * np.cos(course)
        y += vm * np.sin(course)
        ex = x - x_true[i]
        ey = y - y_true[i]
        mx, my = ex.mean(), ey.mean()
        dx, dy = ex - mx, ey - my
        out[i] = (mx, my, dx @ dx / (runs - 1), dy @ dy / (runs - 1), dx @ dy / (runs - 1))
    return out


def main():
    runs = int(sys.argv[1]) if len(sys.argv) > 1 else 20000
    d = sys.argv[2] if len(sys.argv) > 2 else DEFAULT_OXTS
    v, theta, beta, psi0 = read_kitti_steps(d)
    monte_carlo(v[:50], theta[:50], beta[:50], psi0, runs, 0.01, 0.0005, 0.005)  # warm-up
    t, cpu0 = time.perf_counter(), time.process_time()
    out = monte_carlo(v, theta, beta, psi0, runs, 0.01, 0.0005, 0.005)
    secs, cpu = time.perf_counter() - t, time.process_time() - cpu0
    rate = runs * len(v) / secs
    print(
        f"numpy (gaussian, numpy {np.__version__})  runs={runs} steps={len(v)} wall={secs:.3f}s cpu={cpu:.2f}s  "
        f"{rate / 1e6:.2f} M sample-steps/s wall, {runs * len(v) / cpu / 1e6:.2f} per CPU-second   (last step: sd_x={np.sqrt(out[-1, 2]):.4f} m, sd_y={np.sqrt(out[-1, 3]):.4f} m)"
    )
    print(f"RESULT numpy={rate / 1e6:.2f} numpy_cpu={runs * len(v) / cpu / 1e6:.2f} (M sample-steps/s wall, per CPU-second)")


if __name__ == "__main__":
    main()
