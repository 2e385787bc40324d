"""Where a large-N trial's overlaps come from: pairs entering the sensing radius outside C*?

    python benchmarks/pcca_overlaps.py POLICY N RADIUS LQR_MAX_SPEED [STEPS [SEED]]
    e.g. python benchmarks/pcca_overlaps.py pcca 500 10 6

C* (paper Sec. II, after eq. r2_barrier): h >= 0 and h' + lambda1 h >= 0. A pair that enters the
radius inside C* is one the filter can keep apart (eq. h_constr); one that enters outside it
is the radius's fault. One trial (paper density, seed 0, full horizon): every entry of a pair
into the radius (h' + lambda1 h at that sample, closing speed), then the 8 worst pairs of the
trial: when they entered the radius, how, and how crowded agent i was at the worst sample.
"""
import sys
import time
from dataclasses import replace

import numpy as np
from scipy.spatial import cKDTree

from cbf_marl.barriers import pair_index
from cbf_marl.montecarlo.outcomes import trajectory_extras
from cbf_marl.montecarlo.trial import run_trial
from cbf_marl.params import ArenaParams, scaled_params
from cbf_marl.scenarios import sample_trials


def main() -> None:
    pol, n, R, V = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
    steps = int(sys.argv[5]) if len(sys.argv) > 5 else None
    seed = int(sys.argv[6]) if len(sys.argv) > 6 else 0
    params = scaled_params(n, replace(ArenaParams(), lqr_max_speed=V))
    (sc,) = sample_trials(1, seed=seed, params=params, n_agents=n)
    t0 = time.process_time()
    res = run_trial(pol, sc, params, sensing_radius=R, max_steps=steps)
    print(f"{pol} N={n} R={R} V={V} seed={seed}: steps {res.steps}, h_min {res.h_min:.4f}, "
          f"converged {res.converged}, CPU {time.process_time()-t0:.1f} s")
    p, v, _ = res.trajectory()
    r2, lam1 = params.true_r_sq, params.lambda1
    speed = np.linalg.norm(v, axis=2)
    print(f"max speed {speed.max():.2f} m/s (99.9% {np.quantile(speed, 0.999):.2f})")
    # entries into the radius: pairs within R at k and not at k-1
    prev: set = set()
    ent_psi: list[float] = []
    ent_w: list[float] = []
    ent_key: list[tuple[int, int, int]] = []
    for k in range(p.shape[0]):
        pr = cKDTree(p[k]).query_pairs(R, output_type="ndarray")
        cur = set(map(tuple, np.sort(pr, axis=1).tolist()))
        if k > 0:
            new = np.array(sorted(cur - prev), dtype=int).reshape(-1, 2)
            if len(new):
                xi = p[k, new[:, 0]] - p[k, new[:, 1]]
                vr = v[k, new[:, 0]] - v[k, new[:, 1]]
                h = (xi * xi).sum(1) - r2
                hd = 2 * (xi * vr).sum(1)
                ent_psi += list(hd + lam1 * h)
                ent_w += list(-(xi * vr).sum(1) / np.sqrt((xi * xi).sum(1)))
                ent_key += [(k, a, b) for a, b in new]
        prev = cur
    psi, w = np.array(ent_psi), np.array(ent_w)
    out = psi < 0
    print(f"radius entries {len(psi)}, outside C* (h' + lambda1 h < 0) {out.sum()}, "
          f"closing speed at entry: max {w.max():.2f}, 99% {np.quantile(w, 0.99):.2f} m/s; "
          f"entries closing faster than 12 m/s {(w > 12).sum()}")
    ex = trajectory_extras(p, v, sc.goals, r2)
    pm = np.array(ex["pair_h_min"])
    iu, ju = pair_index(n)
    worst = np.argsort(pm)[:8]
    bad_pairs = {(int(iu[m]), int(ju[m])) for m in worst}
    for m in worst:
        i, j = int(iu[m]), int(ju[m])
        xi = p[:, i] - p[:, j]
        d = np.linalg.norm(xi, axis=1)
        kmin = int(np.argmin(d))
        inside = d <= R
        ke = kmin  # the last entry into the radius before the worst sample
        while ke > 0 and inside[ke - 1]:
            ke -= 1
        vr = v[:, i] - v[:, j]
        h = d**2 - r2
        psi_t = 2 * (xi * vr).sum(1) + lam1 * h  # h' + lambda1 h
        nb = len(cKDTree(p[kmin]).query_ball_point(p[kmin, i], R)) - 1
        print(f"pair ({i},{j}): h_min {pm[m]:.3f} at k={kmin} (d={d[kmin]:.3f}); "
              f"entered R at k={ke}: d={d[ke]:.2f}, closing {-(xi[ke] @ vr[ke]) / d[ke]:.2f} m/s, "
              f"h'+l1 h={psi_t[ke]:.1f}; speeds {speed[ke, i]:.2f},{speed[ke, j]:.2f}; "
              f"min over [ke,kmin] of h'+l1 h {psi_t[ke : kmin + 1].min():.1f}; "
              f"neighbours of i at kmin {nb}")
    n_bad = sum(1 for (_, a, b), o in zip(ent_key, out, strict=True) if o and (a, b) in bad_pairs)
    print("entries outside C* among the 8 worst pairs:", n_bad)


if __name__ == "__main__":
    main()
