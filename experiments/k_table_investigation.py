"""Which model does the consensus K table of the paper (Sec. VI-A) belong to?

The printed ``K_Alg.1`` (= ``K_Alg.2``) is not the LQR gain of the printed ``A`` with
``B = I_6, Q = 10 I, R = I`` (docs/k_table_investigation.md).  This script tests a list of hypotheses and,
for each, reports the max abs deviation of the hypothesis' gain from the table and/or the
residual of the CARE evaluated at the table.

Two tools are used:

* forward: compute the LQR gain of a candidate (A, B, Q, R) and compare entrywise with the table;
* inverse: the table is symmetric, so with ``B = R = I`` the gain equals the Riccati solution
  ``P`` and the CARE reads ``A'K + K A - K^2 + Q = 0``.  Given the table this is *linear* in
  ``A`` and in ``Q``, so the model implied by the table can be solved for directly and compared
  with the printed one.  The table's 4-decimal rounding sets a noise floor for the residual,
  estimated here by Monte Carlo over uniform rounding errors.

Usage::

    python experiments/k_table_investigation.py --out results/k_table

No library code lives here; only numpy / scipy / python-control. Prints one PASS or FAIL line (the
table is the 4-decimal rounding of ``lqr(A/5, I, 10 I, I)``) and exits non-zero on a failure.
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np
import scipy.linalg as sla

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _common import (check, keep_freed_memory, make_parser, prepare_out, provenance, run, set_threads,  # noqa: E402
                     write_json)
import _lqr_ref  # noqa: E402
from _k_table_report import render_report  # noqa: E402
from _report import write_report  # noqa: E402

# ----------------------------------------------------------------------------------------------
# The paper's printed data (arrl-paper.tex, Sec. VI-A), transcribed literally.
# ----------------------------------------------------------------------------------------------
A_PRINTED = np.array(
    [
        [-5.0, 2.0, 3.0, 0.0, 0.0, 0.0],
        [2.0, -6.0, 0.0, 0.0, 1.0, 3.0],
        [3.0, 0.0, -5.0, 2.0, 0.0, 0.0],
        [0.0, 0.0, 2.0, -2.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0, -4.0, 3.0],
        [0.0, 3.0, 0.0, 0.0, 3.0, -6.0],
    ]
)
X0_PRINTED = np.array([0.3, 0.5, 0.4, 0.8, 0.9, 0.6])
EIGS_PRINTED = np.array([-10.00, -8.27, -6.00, -3.00, -0.72, 0.0])
K_TABLE = np.array(  # K_Alg.1; K_Alg.2 is printed identical to 4 decimals
    [
        [2.3868, 0.2731, 0.4239, 0.0342, 0.0125, 0.0318],
        [0.2731, 2.2564, 0.0319, 0.0010, 0.1899, 0.4100],
        [0.4239, 0.0319, 2.3884, 0.3161, 0.0004, 0.0017],
        [0.0342, 0.0010, 0.3161, 2.8112, -0.0001, -0.0001],
        [0.0125, 0.1899, 0.0004, -0.0001, 2.5188, 0.4408],
        [0.0318, 0.4100, 0.0017, -0.0001, 0.4408, 2.2781],
    ]
)
N = 6
I6 = np.eye(N)
Q_PAPER = 10.0 * I6
R_PAPER = I6
# f(t) = 0.3 (sin t + cos t + 0.02): f(0) = 0.3 * 1.02; worst case scaling eps_sc = 2 (paper).
F0 = 0.3 * 1.02
EPS_SC = 2.0
# Graph edges of the printed A (0-based), i.e. its nonzero off-diagonal pattern.
EDGES = [(0, 1), (0, 2), (1, 4), (1, 5), (2, 3), (4, 5)]

ROUND_HALF_UNIT = 0.5e-4  # half a unit in the table's 4th decimal: the rounding error bound
N_MC_ROUNDING = 2000  # Monte Carlo draws for the rounding noise floor of CARE residuals
N_MC_ROUNDING_QUICK = 200  # ... with --quick


def care_p(A, B, Q, R):
    return sla.solve_continuous_are(A, B, Q, R)


def maxdev(M):
    return float(np.max(np.abs(M - K_TABLE)))


def care_residual(A, K, Q, B=I6, R=I6):
    """Max abs entry of A'P + PA - P B R^-1 B' P + Q with P taken as the table (needs B = R = I
    for P = K; for other B, R the caller passes the P implied by the table)."""
    S = B @ np.linalg.solve(R, B.T)
    return float(np.max(np.abs(A.T @ K + K @ A - K @ S @ K + Q)))


def rounding_floor(A, K_true, Q, rng, n_draws=N_MC_ROUNDING):
    """Distribution of the CARE residual caused only by rounding K_true to 4 decimals
    (symmetric uniform errors in [-5e-5, 5e-5])."""
    out = []
    for _ in range(n_draws):
        E = rng.uniform(-ROUND_HALF_UNIT, ROUND_HALF_UNIT, size=(N, N))
        E = np.triu(E) + np.triu(E, 1).T
        out.append(care_residual(A, K_true + E, Q))
    out = np.array(out)
    # worst-case linear bound: |A'E + EA - KE - EK| <= (|A|'+|K|) |E| + |E| (|A|+|K|)
    M = np.abs(A) + np.abs(K_true)
    J = np.full((N, N), ROUND_HALF_UNIT)
    bound = float(np.max(M.T @ J + J @ M))
    return {"mc_median": float(np.median(out)), "mc_p99": float(np.quantile(out, 0.99)),
            "mc_max": float(out.max()), "linear_worst_case_bound": bound}


def kleinman(A, B, Q, R, K0, iters):
    """Model-based Kleinman iterations (Theorem 2 of the paper); returns the list K_1..K_iters."""
    Ks, K = [], K0
    for _ in range(iters):
        Ak = A - B @ K
        P = sla.solve_continuous_lyapunov(Ak.T, -(Q + K.T @ R @ K))
        K = np.linalg.solve(R, B.T @ P)
        Ks.append(K)
    return Ks


def sym_basis():
    basis = []
    for i in range(N):
        for j in range(i, N):
            E = np.zeros((N, N))
            E[i, j] = E[j, i] = 1.0
            basis.append(((i, j), E))
    return basis


def laplacian_from_weights(weights, edges):
    L = np.zeros((N, N))
    for w, (i, j) in zip(weights, edges):
        L[i, j] = L[j, i] = w
    L -= np.diag(L.sum(axis=1))
    return L  # this is "A = -Laplacian": off-diagonals w >= 0, rows sum to zero


def implied_laplacian_weights(K, Q, edges):
    """Least-squares edge weights w so that A(w) = laplacian_from_weights(w) satisfies the CARE
    A'K + KA - K^2 + Q = 0 (linear in w).  Returns (w, residual max abs)."""
    cols = []
    for e in edges:
        Ae = laplacian_from_weights([1.0], [e])
        cols.append((Ae.T @ K + K @ Ae)[np.triu_indices(N)])
    M = np.stack(cols, axis=1)
    rhs = (K @ K - Q)[np.triu_indices(N)]
    w, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    A_w = laplacian_from_weights(w, edges)
    return w, A_w, care_residual(A_w, K, Q)


def main(argv=None):
    ap = make_parser(__doc__.splitlines()[0], default_out="results/k_table_investigation")
    args = ap.parse_args(argv)
    set_threads(args.threads)
    keep_freed_memory()
    # The LQR references: python-control (the independent reference) in the full run; with --quick its SciPy
    # route (experiments/_lqr_ref.py: the same gains bit for bit, without importing python-control).
    scipy_route = bool(args.quick)

    def lqr_gain(A, B, Q, R):
        return _lqr_ref.lqr_gain(A, B, Q, R, scipy=scipy_route)

    rng = np.random.default_rng(args.seed)
    out = prepare_out(args.out)

    A = A_PRINTED
    res = {"seed": args.seed, "checks": {}, "forward": [], "inverse": {}, "kleinman": [],
           "typo_search": [], "data": {"A_printed": A.tolist(), "x0": X0_PRINTED.tolist(),
                                       "K_table": K_TABLE.tolist()}}
    chk = res["checks"]
    chk["A_symmetric"] = bool(np.array_equal(A, A.T))
    chk["A_row_sums"] = A.sum(axis=1).tolist()
    chk["K_table_symmetric_max_asym"] = float(np.max(np.abs(K_TABLE - K_TABLE.T)))
    eigA = np.sort(np.linalg.eigvalsh(A))
    chk["eig_A_printed"] = eigA.tolist()
    chk["eig_printed_in_paper"] = np.sort(EIGS_PRINTED).tolist()
    chk["eig_max_abs_diff_vs_paper_2dp"] = float(np.max(np.abs(np.round(eigA, 2)
                                                               - np.sort(EIGS_PRINTED))))
    eigK = np.sort(np.linalg.eigvalsh(K_TABLE))
    chk["eig_K_table"] = eigK.tolist()
    # For a symmetric A commuting with K (same eigenvectors) and Q = qI, B = R = I, each
    # eigenpair obeys 2 lam p - p^2 + q = 0, i.e. lam = (p^2 - q) / (2p).
    lam_from_K = (eigK**2 - 10.0) / (2.0 * eigK)
    chk["eig_A_implied_by_eig_K_if_commuting_q10"] = np.sort(lam_from_K).tolist()
    chk["ratio_eigA_over_implied"] = [float(a / b) if abs(b) > 1e-3 else None
                                      for a, b in zip(eigA, np.sort(lam_from_K))]
    chk["closed_loop_eig_printed_A_minus_K_table"] = np.sort(
        np.linalg.eigvals(A - K_TABLE).real).tolist()
    chk["closed_loop_eig_A_over_5_minus_K_table"] = np.sort(
        np.linalg.eigvals(A / 5 - K_TABLE).real).tolist()
    chk["commutator_A_Ktable_max_abs"] = float(np.max(np.abs(A @ K_TABLE - K_TABLE @ A)))

    # -------------------------------- forward hypotheses -------------------------------------
    def fwd(name, A_h, B_h, Q_h, R_h, note=""):
        K = lqr_gain(A_h, B_h, Q_h, R_h)
        P = care_p(A_h, B_h, Q_h, R_h)
        row = {"hypothesis": name, "maxdev_K": maxdev(K), "maxdev_P": maxdev(P), "note": note}
        res["forward"].append(row)
        return K

    fwd("printed A, B=I, Q=10I, R=I (paper's claim)", A, I6, Q_PAPER, R_PAPER)
    fwd("A transposed (A is symmetric, so identical)", A.T, I6, Q_PAPER, R_PAPER)
    fwd("-A (sign flip)", -A, I6, Q_PAPER, R_PAPER)
    fwd("printed A, Q=I, R=I", A, I6, I6, R_PAPER)
    fwd("printed A, Q=10I, R=0.1I", A, I6, Q_PAPER, 0.1 * I6)
    fwd("printed A, Q=10I, R=10I", A, I6, Q_PAPER, 10 * I6)
    fwd("printed A, Q=100I, R=I", A, I6, 100 * I6, R_PAPER)
    fwd("camouflaged A + B F(0), F(0) = -0.3*1.02 I", A - F0 * I6, I6, Q_PAPER, R_PAPER)
    fwd("camouflaged A - B F(0) (other sign)", A + F0 * I6, I6, Q_PAPER, R_PAPER)
    fwd("worst-case attacker A~ = A - 2*0.3*1.02 I", A - EPS_SC * F0 * I6, I6, Q_PAPER, R_PAPER)
    for dt in (0.01,):
        # zero-order-hold input matrix via the augmented exponential
        M = np.zeros((2 * N, 2 * N)); M[:N, :N] = A * dt; M[:N, N:] = I6 * dt
        EM = sla.expm(M); Ad, Bd = EM[:N, :N], EM[:N, N:]
        Kd = _lqr_ref.dlqr_gain(Ad, Bd, Q_PAPER, R_PAPER, scipy=scipy_route)
        Pd = sla.solve_discrete_are(Ad, Bd, Q_PAPER, R_PAPER)
        res["forward"].append({"hypothesis": f"discrete LQR of ZOH(A, I, dt={dt}), Q=10I, R=I",
                               "maxdev_K": maxdev(np.asarray(Kd)), "maxdev_P": maxdev(Pd),
                               "note": "per-sample weights, no dt scaling"})
        Kd2 = _lqr_ref.dlqr_gain(Ad, Bd, Q_PAPER * dt, R_PAPER * dt, scipy=scipy_route)
        res["forward"].append({"hypothesis": f"discrete LQR of ZOH(A, I, dt={dt}), Q=10I dt, R=I dt",
                               "maxdev_K": maxdev(np.asarray(Kd2)), "maxdev_P": None,
                               "note": "same gain as the row above: K is invariant under joint (Q,R) scaling"})
    # scalings of A relative to B (the only thing a scalar B = bI changes: K depends on A/b)
    for c in (2.0, 4.0, 5.0, 6.0, 10.0):
        fwd(f"A/{c:g}, B=I, Q=10I, R=I", A / c, I6, Q_PAPER, R_PAPER)
    fwd("printed A, B=5I, Q=10I, R=I (same gain as A/5, B=I)", A, 5 * I6, Q_PAPER, R_PAPER,
        "LQR gain invariant under (A,B)->(cA,cB) and (Q,R)->(aQ,aR)")
    fwd("A/5, B=I, Q=I, R=I", A / 5, I6, I6, R_PAPER)
    fwd("A/5 with camouflage, A/5 - 0.306 I", A / 5 - F0 * I6, I6, Q_PAPER, R_PAPER)

    # 1D fit of the scale c in A/c (forward), golden-section-like dense scan then refine
    cs = np.linspace(4.9, 5.1, 20001)
    devs = np.array([maxdev(care_p(A / c, I6, Q_PAPER, R_PAPER)) for c in cs[::100]])
    c_coarse = cs[::100][np.argmin(devs)]
    fine = np.linspace(c_coarse - 0.002, c_coarse + 0.002, 401 if args.quick else 4001)   # --quick: step 1e-5
    fdev = np.array([maxdev(care_p(A / c, I6, Q_PAPER, R_PAPER)) for c in fine])
    ok = fine[fdev <= ROUND_HALF_UNIT]
    res["inverse"]["scale_c_grid_step"] = float(fine[1] - fine[0])
    res["inverse"]["scale_c_best"] = float(fine[np.argmin(fdev)])
    res["inverse"]["scale_c_best_maxdev"] = float(fdev.min())
    res["inverse"]["scale_c_interval_consistent_with_rounding"] = (
        {"lo": float(ok.min()), "hi": float(ok.max())} if ok.size else None)

    # closed form: A symmetric, B = R = I, Q = qI  =>  P = A + (A^2 + qI)^(1/2) (a function of A,
    # so it commutes with A); check on both candidates
    for name, A_h in [("printed A", A), ("A/5", A / 5)]:
        P_cf = A_h + np.real(sla.sqrtm(A_h @ A_h + Q_PAPER))
        res["inverse"][f"closed_form_P[{name}]_maxdev"] = maxdev(P_cf)

    # table vs round(K_{A/5}, 4)
    K5 = lqr_gain(A / 5, I6, Q_PAPER, R_PAPER)
    res["inverse"]["K_A_over_5"] = K5.tolist()
    res["inverse"]["K_A_over_5_maxdev"] = maxdev(K5)
    res["inverse"]["round4_K_A_over_5_equals_table_entries"] = int(
        np.sum(np.isclose(np.round(K5, 4), K_TABLE, atol=1e-12, rtol=0)))
    res["inverse"]["round4_mismatch_entries"] = [
        {"ij": [int(i), int(j)], "K": float(K5[i, j]), "table": float(K_TABLE[i, j])}
        for i, j in zip(*np.nonzero(~np.isclose(np.round(K5, 4), K_TABLE, atol=1e-12, rtol=0)))]

    # -------------------------------- inverse (CARE at the table) -----------------------------
    inv = res["inverse"]
    # noise floor: residual of the CARE at (true solution + 4-decimal rounding error)
    n_mc = N_MC_ROUNDING_QUICK if args.quick else N_MC_ROUNDING
    floor_printed = rounding_floor(A, lqr_gain(A, I6, Q_PAPER, R_PAPER), Q_PAPER, rng, n_mc)
    floor_a5 = rounding_floor(A / 5, K5, Q_PAPER, rng, n_mc)
    inv["care_residual_table_printed_A_Q10"] = care_residual(A, K_TABLE, Q_PAPER)
    inv["care_residual_table_A_over_5_Q10"] = care_residual(A / 5, K_TABLE, Q_PAPER)
    inv["rounding_floor_printed_A"] = floor_printed
    inv["rounding_floor_A_over_5"] = floor_a5
    for name, A_h in [("printed A", A), ("A/5", A / 5)]:
        Qi = K_TABLE @ K_TABLE - A_h.T @ K_TABLE - K_TABLE @ A_h
        inv[f"Q_implied[{name}]"] = Qi.tolist()
        inv[f"Q_implied[{name}]_maxdev_from_10I"] = float(np.max(np.abs(Qi - Q_PAPER)))
    # general scalar family for the printed A:  A'K + KA + alpha K^2 + beta I = 0
    # (covers Q = qI, R = rI, B = bI, and "table = P instead of K").
    cols = [(A.T @ K_TABLE + K_TABLE @ A)[np.triu_indices(N)],
            (K_TABLE @ K_TABLE)[np.triu_indices(N)], I6[np.triu_indices(N)]]
    M = np.stack(cols[1:], axis=1)
    ab, *_ = np.linalg.lstsq(M, -cols[0], rcond=None)
    Rres = A.T @ K_TABLE + K_TABLE @ A + ab[0] * K_TABLE @ K_TABLE + ab[1] * I6
    inv["scalar_family_fit_printed_A"] = {
        "alpha": float(ab[0]), "beta": float(ab[1]), "residual_max_abs": float(np.abs(Rres).max()),
        "reading": "alpha = -b^2/r (table = P) and beta = q; alpha=-5, beta=50 <=> A/5,Q=10I"}
    # implied symmetric A (unique: X -> KX + XK is invertible on symmetric X since K > 0)
    A_impl = sla.solve_continuous_lyapunov(K_TABLE, K_TABLE @ K_TABLE - Q_PAPER)
    inv["A_implied_symmetric_Q10"] = A_impl.tolist()
    inv["A_implied_times_5_maxdev_from_printed_A"] = float(np.max(np.abs(5 * A_impl - A)))
    inv["A_implied_row_sums"] = A_impl.sum(axis=1).tolist()
    # Laplacian-structured A on the printed graph, and on the complete graph
    w, A_w, r_w = implied_laplacian_weights(K_TABLE, Q_PAPER, EDGES)
    inv["laplacian_weights_printed_graph"] = {
        "edges_1based": [[i + 1, j + 1] for i, j in EDGES], "weights": w.tolist(),
        "printed_weights": [float(A[i, j]) for i, j in EDGES],
        "ratio_printed_over_implied": [float(A[i, j] / wi) for (i, j), wi in zip(EDGES, w)],
        "care_residual": r_w}
    all_edges = [(i, j) for i in range(N) for j in range(i + 1, N)]
    w_all, _, r_all = implied_laplacian_weights(K_TABLE, Q_PAPER, all_edges)
    inv["laplacian_weights_complete_graph"] = {
        "edges_1based": [[i + 1, j + 1] for i, j in all_edges], "weights": w_all.tolist(),
        "care_residual": r_all}
    inv["eig_A_implied"] = np.sort(np.linalg.eigvalsh(A_impl)).tolist()
    inv["eig_A_implied_times_5"] = (5 * np.sort(np.linalg.eigvalsh(A_impl))).tolist()

    # -------------------------------- Kleinman stopped early ---------------------------------
    for K0_name, K0 in [("0.1 I", 0.1 * I6), ("I", I6), ("1e-6 I (K0 = 0 is not admissible: "
                                                         "A has a zero eigenvalue)", 1e-6 * I6)]:
        Ks = kleinman(A, I6, Q_PAPER, R_PAPER, K0, 12)
        devs = [maxdev(K) for K in Ks]
        res["kleinman"].append({"system": "printed A", "K0": K0_name,
                                "maxdev_per_iteration": devs, "min_maxdev": float(min(devs))})
        Ks5 = kleinman(A / 5, I6, Q_PAPER, R_PAPER, K0, 12)
        devs5 = [maxdev(K) for K in Ks5]
        res["kleinman"].append({"system": "A/5", "K0": K0_name,
                                "maxdev_per_iteration": devs5, "min_maxdev": float(min(devs5))})

    # -------------------------------- single-entry typo in A ---------------------------------
    # For each symmetric position (i, j) of A, the best single value v (A_ij = A_ji = v; and,
    # for a Laplacian-preserving edit, diagonal rows re-balanced) by CARE least squares: the
    # CARE residual is affine in v, so the optimum is closed form.
    base_full = A.T @ K_TABLE + K_TABLE @ A - K_TABLE @ K_TABLE + Q_PAPER
    for (i, j), E in sym_basis():
        for mode in ("entry", "laplacian_edge"):
            if mode == "laplacian_edge" and i == j:
                continue
            if mode == "entry":
                D = E
            else:
                D = laplacian_from_weights([1.0], [(i, j)])
            G = D.T @ K_TABLE + K_TABLE @ D
            # residual(v) = base + (v - A_ij) G ; minimise Frobenius norm
            t = -np.sum(G * base_full) / np.sum(G * G)
            r = float(np.max(np.abs(base_full + t * G)))
            A_h = A + t * D
            try:
                dev = maxdev(lqr_gain(A_h, I6, Q_PAPER, R_PAPER))
            except (np.linalg.LinAlgError, ValueError):   # an edit can make the CARE unsolvable
                dev = None
            res["typo_search"].append({"ij_1based": [i + 1, j + 1], "mode": mode,
                                       "best_value": float(A[i, j] + t), "printed": float(A[i, j]),
                                       "care_residual": r, "maxdev_K": dev})
    best_typo = min(res["typo_search"], key=lambda r: r["care_residual"])
    res["typo_best"] = best_typo

    # -------------------------------- conclusion ---------------------------------------------
    res["conclusion"] = (
        "K_table = lqr(A/5, I, 10 I, I) (equivalently lqr(A, 5 I, 10 I, I)) to max abs deviation "
        f"{maxdev(K5):.2e} (<= half a unit of the 4th decimal); the printed model gives "
        f"{res['forward'][0]['maxdev_K']:.3f}.")

    n_equal = res["inverse"]["round4_K_A_over_5_equals_table_entries"]
    res["acceptance_checks"] = {
        "table_is_lqr_of_A_over_5": check(maxdev(K5) <= ROUND_HALF_UNIT and n_equal == N * N,
                                          f"max abs deviation of lqr(A/5, I, 10 I, I) from the table {maxdev(K5):.2e} "
                                          f"(required <= {ROUND_HALF_UNIT:g}); {n_equal} of {N * N} entries equal "
                                          "the table after rounding to 4 decimals (required all)")}
    res["provenance"] = provenance()
    write_json(out / "results.json", res)
    write_report(out / "report.md", render_report(res, quick=args.quick))
    print(res["conclusion"])
    return res


if __name__ == "__main__":
    run(main, "k_table_investigation")
