"""Issue 23 prototype, NOT the product: certainty-equivalent adaptive LQR on a
ridge fit of the whole (A, B), with an evidence-based commit. Offline, numpy
and scipy only (`python -m venv v && v/bin/pip install numpy scipy`).

    python ce_prototype.py --n 20 --r 2 --k 2 --reps 100 --seed0 101
    python ce_prototype.py --n 50 --r 3 --k 3 --reps 100 --seed0 101 [--set key=value ...] [-v]

Plants as src/family.rs describes them (A = V diag(lambda) V', V orthogonal,
`k` unstable |lambda| in [1.15, 1.35] with random signs, the rest in
(-0.9, 0.9); B ~ N(0, 1); noise N(0, I); x(0) = 0), drawn with numpy's
generator, so not the Rust sweep's plants bit for bit.

The learner:
1. Free response: u = dither N(0, 1) until ||x|| > detect sqrt(p) noise levels.
2. From then on, every row: the ridge fit of x(t+1) on [x(t); u(t)] over all
   rows (weight `ridge`: theta entries ~ N(0, 1/ridge) a priori; the
   normal equations are fine offline, the product would use its Givens QR),
   its LQR gain (Q = I, R = I) applied with the dither.
3. Commit once every test holds:
   - the gain was refitted at least `holdfrac` x the free response's rows;
   - the last `quiet` one-step predictions (made before their row was
     fitted) missed by at most `resid` x the noise level (the median ||x||
     of the free response's first third), and ||x|| fell over those rows;
   - the fitted closed loop's rho is below `fullmargin`;
   - the `quantile` of rho(M_s + N_s L Q) over draws from the reduced fit
     on the fitted model's unstable invariant subspace (|mu| > `thr`) is
     below `margin`.
   `resid=0` uses the older rule instead: ||x|| at most `settle` x the
   noise level over the last `quiet` rows.
Success is the truth: rho(A + B L) < 1 for the committed L.
"""
import argparse, json, sys
import numpy as np
import scipy.linalg as sla

UMIN, UMAX, SMAX = 1.15, 1.35, 0.9


def draw(n, r, k, seed):
    rng = np.random.default_rng(seed)
    g = rng.standard_normal((n, n))
    v, rr = np.linalg.qr(g)
    v = v * np.sign(np.diag(rr))
    lam = np.empty(n)
    for i in range(n):
        u = rng.random()
        if i < k:
            m = UMIN + (UMAX - UMIN) * u
            lam[i] = m if rng.random() < 0.5 else -m
        else:
            lam[i] = SMAX * (2 * u - 1)
    a = v @ np.diag(lam) @ v.T
    a = (a + a.T) / 2
    b = rng.standard_normal((n, r))
    return a, b, v[:, :k], lam[:k]


def dlqr(m, nn, qc=None, rc=None):
    k, r = nn.shape
    qc = np.eye(k) if qc is None else qc
    rc = np.eye(r) if rc is None else rc
    try:
        p = sla.solve_discrete_are(m, nn, qc, rc)
    except Exception:
        return None
    if not np.all(np.isfinite(p)):
        return None
    return -np.linalg.solve(nn.T @ p @ nn + rc, nn.T @ p @ m)


def rho(m):
    return np.max(np.abs(np.linalg.eigvals(m))) if m.size else 0.0




def real_invariant(ah, thr):
    ev, vec = np.linalg.eig(ah)
    keep = np.abs(ev) > thr
    if not np.any(keep):
        return np.zeros((ah.shape[0], 0)), ev
    v = vec[:, keep]
    basis = np.hstack([v.real, v.imag])
    basis = basis[:, np.linalg.norm(basis, axis=0) > 1e-9]
    q, s, _ = np.linalg.svd(basis, full_matrices=False)
    return q[:, : int(np.sum(keep))], ev


def run(n, r, k, seed, o, horizon=400):
    a, b, vu, lam = draw(n, r, k, seed)
    rng = np.random.default_rng(seed + 10_000_019)
    x = np.zeros(n)
    X0, U, X1 = [], [], []
    gain = np.zeros((r, n))
    free, committed, since = True, None, 0
    peak, commit_step, hist = 0.0, None, []
    why = ""
    diag = {}
    resid = []
    for t in range(horizon):
        if committed is not None:
            u = committed @ x
        else:
            u = gain @ x + o["dither"] * rng.standard_normal(r)
        nxt = a @ x + b @ u + rng.standard_normal(n)
        nn = np.linalg.norm(nxt)
        if not np.isfinite(nn) or nn > 1e30:
            return dict(ok=False, steps=None, peak=np.inf, why="explode")
        peak = max(peak, nn)
        x_prev = x
        x = nxt
        if committed is not None:
            if t > commit_step + 30:
                break
            continue
        X0.append(x_prev); U.append(u); X1.append(nxt)
        hist.append(nn)
        if free:
            if nn > o["detect"] * np.sqrt(n) or len(X0) >= o["cap"]:
                free = False
                free_rows = len(X0)
                # the noise level: the median norm of the first rows, per sqrt(p)
                level = np.median(hist[: max(3, free_rows // 3)])
            else:
                continue
        if "prev_fit" in diag:
            pa, pb = diag["prev_fit"]
            resid.append(np.linalg.norm(nxt - pa @ x_prev - pb @ u))
        z = np.hstack([np.array(X0), np.array(U)])
        y = np.array(X1)
        zz = z.T @ z + o["ridge"] * np.eye(n + r)
        th = np.linalg.solve(zz, z.T @ y).T
        ah, bh = th[:, :n], th[:, n:]
        diag["prev_fit"] = (ah, bh)
        if o["qeps"] < 1.0:
            qu, _ = real_invariant(ah, o["thr"])
            qc = qu @ qu.T + o["qeps"] * np.eye(n)
        else:
            qc = np.eye(n)
        kg = dlqr(ah, bh, qc, o["rcost"] * np.eye(r))
        if kg is None:
            continue
        gain = kg
        since += 1
        # the commit test
        rows = len(X0)
        q, ev = real_invariant(ah, o["thr"])
        kq = q.shape[1]
        if kq == 0 or since < max(o["minhold"], o["holdfrac"] * free_rows):
            continue
        diag.setdefault("true_ok", []).append((t, rho(a + b @ kg) < 1))
        if o["resid"] > 0:
            settled = len(resid) >= o["quiet"] and all(v <= o["resid"] * level for v in resid[-o["quiet"]:]) \
                and hist[-1] <= hist[-1 - o["quiet"]]
        else:
            settled = all(h <= o["settle"] * level for h in hist[-o["quiet"]:])
        if not settled:
            continue
        diag.setdefault("settled", t + 1)
        # reduced regression on the fitted unstable subspace: y' ~ M y + N u
        zr = np.hstack([np.array(X0) @ q, np.array(U)])
        yr = np.array(X1) @ q
        zzr = zr.T @ zr + o["ridge"] * np.eye(kq + r)
        thr_ = np.linalg.solve(zzr, zr.T @ yr).T
        res = yr - zr @ thr_.T
        s2 = np.sum(res**2, axis=0) / max(rows - kq - r, 1)
        c = np.linalg.cholesky(np.linalg.inv(zzr))
        lq = kg @ q
        rhos = []
        for _ in range(o["draws"]):
            d = thr_ + (rng.standard_normal(thr_.shape) @ c.T) * np.sqrt(s2)[:, None]
            rhos.append(rho(d[:, :kq] + d[:, kq:] @ lq))
        cq = np.quantile(rhos, o["quantile"])
        diag.setdefault("cq", []).append(round(float(cq), 3))
        if cq < o["margin"] and rho(ah + bh @ kg) < o["fullmargin"]:
            committed = kg
            commit_step = t + 1
    if committed is None:
        return dict(ok=False, steps=None, peak=peak, why="no commit")
    rt = rho(a + b @ committed)
    tr = diag.get("true_ok", [])
    first_ok = next((tt for i, (tt, _) in enumerate(tr) if all(g for _, g in tr[i:])), None)
    return dict(ok=bool(rt < 1), steps=commit_step, peak=peak, rho=float(rt), lam=lam.round(3).tolist(),
                free=free_rows, true_ok_from=first_ok, settled=diag.get("settled"), cq=diag.get("cq", [])[:6])


D = dict(fullmargin=0.99, resid=1.5, qeps=1.0, rcost=1.0, holdfrac=1.0, dither=1.0, detect=10.0, cap=60, ridge=10.0, thr=0.95, minhold=3, settle=3.0, quiet=2,
         draws=200, quantile=0.99, margin=0.99)

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20); ap.add_argument("--r", type=int, default=2)
    ap.add_argument("--k", type=int, default=2); ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--seed0", type=int, default=1); ap.add_argument("--set", action="append", default=[])
    ap.add_argument("-v", action="store_true")
    a = ap.parse_args()
    o = dict(D)
    for s in a.set:
        kk, v = s.split("="); o[kk] = type(D[kk])(eval(v))
    res = []
    for i in range(a.reps):
        out = run(a.n, a.r, a.k, a.seed0 + i, o)
        res.append(out)
        if not out["ok"] or a.v:
            print(a.seed0 + i, out, file=sys.stderr)
    steps = [x["steps"] for x in res if x["steps"]]
    peaks = [x["peak"] for x in res if np.isfinite(x["peak"])]
    print(json.dumps(dict(n=a.n, r=a.r, k=a.k, reps=a.reps, set=a.set,
        stabilized=sum(x["ok"] for x in res) / len(res),
        median_steps=float(np.median(steps)) if steps else None,
        p90=float(np.quantile(steps, .9)) if steps else None,
        med_peak=round(float(np.log10(np.median(peaks))), 2), max_peak=round(float(np.log10(max(peaks))), 2))))
