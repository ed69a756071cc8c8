"""Camouflage designed by gradient against a learning attacker (docs/theory.md, section 9).

Compares, at the same ISS bound ``gamma`` (default: the paper's, ``0.3 (sqrt 2 + 0.02)``) and the same
exploration (probe, 200 samples at 0.01 s), the designs

* ``none``            no camouflage;
* ``paper``           ``F(t) = -0.3 (sin t + cos t + 0.02) I``;
* ``constant``        the best constant ``F`` within the bound (gradient on the covert damage; for the
                      LS identification error every ``gamma * orthogonal`` matrix ties, see report);
* ``random_fourier``  a seeded random truncated Fourier series, normalised to ``gamma``;
* ``optimized_id``    Fourier family, maximising the LS eavesdropper's identification error (objective a);
* ``optimized_game``  Fourier family, minimising the covert damage against the learning attacker
                      (objective b) in an alternating game with it.

Every reported number is measured at evaluation accuracy (10 RK4 substeps, attack-window step 0.01 s)
against a freshly trained learning attacker (camouflage-aware identifier with a learned time basis +
gradient-trained stealthy attack signal). Consensus: the *printed* ``A`` of Sec. VI-A; the grid: the
linearised Kundur grid of docs/kundur.md.

Usage::

    python experiments/camouflage_design.py --out results/camouflage [--system consensus|kundur] [--quick]
    python experiments/camouflage_design.py --out DIR --sweep-seeds 8 --sweep-gammas 0.5 1 2 [--quick]
        [--backend serial|ray] [--workers N] [--address ADDR]      # designs over seeds and budgets

Prints one PASS or FAIL line (ISS bound respected, learner exact) and exits non-zero on a failure.
"""
from __future__ import annotations

import functools
import math
import pathlib
import sys
import tempfile
import time
from types import SimpleNamespace

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _camouflage_figures import figures, nonlinear_figure  # noqa: E402
from _camouflage_report import report  # noqa: E402
from _camouflage_sweep import METRICS, report as sweep_report, sweep_main  # noqa: E402
from _camouflage_certified import cert_config, certified_checks, frontier, frontier_parts, run_certified  # noqa: E402
from _common import (Progress, add_sweep_arguments, atomic_path, check, importable, make_parser, prepare_out,  # noqa: E402
                     provenance, run, keep_freed_memory, set_threads, write_json)
from _lqr_ref import lqr_gain  # noqa: E402
from _report import write_report  # noqa: E402

from arrl_torch import ScalarCamouflage, paper_camouflage  # noqa: E402
from arrl_torch.attacks import attack_gramians, covert_damage  # noqa: E402
from arrl_torch.identify import AwareIdentifier  # noqa: E402
from arrl_torch.metrics import relative_error  # noqa: E402
from arrl_torch.design import (ConstantCamouflage, DesignProblem, FourierCamouflage, MLPCamouflage,  # noqa: E402
                               PiecewiseLinearCamouflage, assess_design, mlp_init, optimize, play_game)
from arrl_torch.design.nonlinear import assess_nonlinear  # noqa: E402
from arrl_torch.signals import paper_f  # noqa: E402
from arrl_torch.systems import consensus_design_problem, kundur_design_problem  # noqa: E402

DESIGNS = ("none", "paper", "constant", "random_fourier", "optimized_id", "optimized_game")
# On the nonlinear grid also the Stackelberg design of the certified study (the first draw of its secret).
NONLINEAR_DESIGNS = DESIGNS + ("stackelberg",)
ISS_RTOL = 1e-9            # ISS check tolerance: the exact normalisation hits gamma up to rounding
ARRL_TOL = 1e-6            # acceptance level of the learner's exactness
REQUIRED = ("iss_respected", "arrl_exact")     # the acceptance checks; the other entries are findings
DT64 = dict(dtype=torch.float64)
SETUP_FIELDS = ("energy_none", "cond_none", "energy_factor", "cond_factor", "T_attack", "T_window", "n_harmonics",
                "substeps_eval", "n_legendre", "n_sines")


def design_problem(system: str, **kw) -> DesignProblem:
    """The :class:`DesignProblem` of ``system`` (``"consensus"`` or ``"kundur"``); ``kw`` overrides its fields.

    * consensus: :func:`arrl_torch.systems.consensus_design_problem` (the printed ``A`` of Sec. VI-A, probe of
      20 sines in 1-100 rad/s, attack window 5-10 s, ``gamma = 0.3 (sqrt 2 + 0.02)``);
    * kundur: :func:`arrl_torch.systems.kundur_design_problem` (the linearised grid in relative coordinates,
      exploration 8 s around the PSS gain ``K0``, attack 15-25 s, ``gamma = 0.3 (sqrt 2 + 0.02) ||K0||_2``).
    """
    if system == "consensus":
        return consensus_design_problem("printed", **kw)
    return kundur_design_problem(**kw)


def paper_design(P: DesignProblem):
    """The paper's coupling: ``-f(t) I`` on the consensus network, ``-f(t) K0`` on the grid."""
    if P.K_explore is None:
        return paper_camouflage(P.n, P.m)
    return ScalarCamouflage(paper_f, P.K_explore)


def config(quick: bool, system: str = "consensus") -> dict:
    if system == "kundur" and not quick:
        # 20 substeps: the grid's fast exciter modes leave the learned K 8e-7 off at 10 (5e-5 at 5).
        # id_lr 0.01: at 0.05 the first Adam step from the paper's shape lowers the LS error (0.112 -> 0.102).
        return dict(K=6, constant_steps=4, id_steps=6, id_lr=0.01, id_starts=2, game_rounds=20, identifier_steps=10,
                    attack_steps=800, game_id_steps=4, game_lr=0.01, game_attack_steps=300, substeps_eval=20,
                    attack_dt_eval=0.01, smarter=True)
    if quick:
        # A smoke run: one step of each optimiser, one game round, short attacker training (the acceptance
        # checks, the ISS bound and the learner's exactness, hold for any design).
        # The grid evaluates at 20 substeps, as in the full run: its fast exciter modes leave the learned K 5e-5
        # off at 5 substeps and 2.9e-6 at 10 (measured in this quick configuration; acceptance 1e-6). A shorter
        # exploration does not help: at 20 substeps the learned K is 5e-6 off with 400 samples (cond_none 2.9e6)
        # and 2e-5 with 300 (3e7), the grid's slow modes being barely excited in 3-4 s.
        # The attack window's RK4 step (attack_dt in the optimisers, attack_dt_eval in the assessment): 0.1 s on
        # the consensus network (its closed loop is slower than 11 rad/s: the undefended covert damage moves by
        # 3e-7 relative against 0.01 s), 0.05 s on the grid (fastest closed-loop mode 40.5 rad/s, h lambda = 2 is
        # inside RK4's stability interval; the undefended damage moves by 8e-5 relative against 0.01 s; 0.1 s
        # diverges), instead of 0.02 s: the window's Gramians were most of the certified section's time.
        # The attack class with one harmonic per input channel (n_harmonics 1: 3 m coefficients, 18 on the consensus
        # network, 12 on the grid, instead of 7 m): every covert damage is an eigenproblem of that size and the
        # model-free bound a Riccati equation of n + 3 m states, so the certified section and the frontier cost
        # a third to a half of what they cost at 3 harmonics (the class stays a Fourier class of >= 3 coefficients,
        # for which the covert damage's dual is exact).
        adt = 0.05 if system == "kundur" else 0.1
        return dict(K=2, constant_steps=1, id_steps=1, id_starts=1, game_rounds=1, identifier_steps=1,
                    attack_steps=30, game_id_steps=1, game_lr=0.01, game_attack_steps=20,
                    substeps_eval=20 if system == "kundur" else 5, attack_dt=adt, attack_dt_eval=adt,
                    n_harmonics=1, smarter=False)
    return dict(K=6, constant_steps=15, id_steps=20, id_starts=2, game_rounds=80, identifier_steps=30,
                attack_steps=1500, game_id_steps=8, game_lr=0.01, game_attack_steps=500, substeps_eval=10,
                attack_dt_eval=0.01, smarter=True, families_steps=8)


def problem_kw(cfg: dict, eps: float) -> dict:
    """The :class:`DesignProblem` fields a configuration sets (the optimisers' 2 RK4 substeps, the evaluation
    accuracy and, where the configuration gives one, the optimisers' attack-window step)."""
    kw = dict(eps=eps, substeps=2, substeps_eval=cfg["substeps_eval"], attack_dt_eval=cfg["attack_dt_eval"])
    kw.update({k: cfg[k] for k in ("attack_dt", "n_harmonics") if k in cfg})
    return kw


def coupling_mask(P: DesignProblem) -> torch.Tensor:
    """Entries of F the designer may use: all on the consensus network; on the grid only those of the PSS
    gain K0 (each machine modulates its own speed feedback). Unstructured couplings across the grid's
    mixed-unit states destabilise the exploration (measured: E/E_none up to 4e15 at a random start)."""
    if P.K_explore is None:
        return torch.ones(P.m, P.n, **DT64)
    return (P.K_explore != 0).to(P.K_explore.dtype)


def fourier_builder(P: DesignProblem, *, exact=False, substeps=None):
    tg = P.t_grid(substeps)
    if P.K_explore is None:
        return lambda ps: FourierCamouflage(ps[0], P.gamma, tg, t0=P.t0, T_window=P.T_explore, exact=exact)
    mask = coupling_mask(P)
    return lambda ps: FourierCamouflage(ps[0] * mask[..., None], P.gamma, tg, t0=P.t0, T_window=P.T_explore,
                                        exact=exact)


def project_on_fourier(P: DesignProblem, cam, K: int) -> torch.Tensor:
    """Least-squares Fourier coefficients ``(m, n, 2K+1)`` of ``cam`` on the exploration grid."""
    tg = P.t_grid()
    probe = FourierCamouflage(torch.zeros(1, P.m, P.n, 2 * K + 1, **DT64), 1.0, tg[:2], t0=P.t0, T_window=P.T_explore)
    basis = probe._basis(tg)                                         # (T, 2K+1)
    F = torch.stack([cam(t).reshape(P.m * P.n) for t in tg])         # (T, mn)
    coef = torch.linalg.lstsq(basis, F, driver="gels").solution      # (2K+1, mn), full column rank
    return coef.T.reshape(P.m, P.n, 2 * K + 1)


def time_average(cam, P: DesignProblem) -> torch.Tensor:
    """Time average of ``F`` over the exploration (trapezoid on the evaluation grid), ``(m, n)``."""
    tg = P.t_grid(P.substeps_eval)
    F = cam.grid_values(tg) if hasattr(cam, "grid_values") else cam(tg)
    F = F.reshape(-1, *F.shape[-3:])[0].expand(tg.shape[0], P.m, P.n)
    w = torch.ones_like(tg)
    w[0] = w[-1] = 0.5
    return torch.einsum("t,tij->ij", w, F) / w.sum()


# ----------------------------------------------------------------------------------------------- the designs
def design_constant(P, cfg, g, log):
    """The best constant for the covert damage (LS = aware attacker for constants), from a perturbed
    ``-gamma I`` (the grid: ``-gamma K0 / ||K0||``, perturbed only where ``K0`` acts, so the start is stable)."""
    log("constant: gradient on the covert damage")
    mask = coupling_mask(P)
    if P.K_explore is None:
        G0 = -torch.eye(P.m, P.n, **DT64) + 0.1 * torch.randn(1, P.m, P.n, generator=g, **DT64)
    else:
        base = -P.K_explore / torch.linalg.matrix_norm(P.K_explore, ord=2)
        G0 = base + 0.1 * base.abs().max() * (base != 0) * torch.randn(1, P.m, P.n, generator=g, **DT64)
    res = optimize(P, lambda ps: ConstantCamouflage(ps[0] * mask, P.gamma), [G0], "damage_ls",
                   steps=cfg["constant_steps"], lr=0.05, log=log)
    return ConstantCamouflage(res.best_params[0] * mask, P.gamma, exact=True), res


def design_optimized_id(P, cfg, coef_rand, paper, log):
    """Gradient ascent on the LS eavesdropper's identification error from two starts: the random series and
    the paper's design projected on the family (F is invariant to the scale of its coefficients; Adam's
    step is absolute, so the start has unit scale)."""
    log("optimized_id: gradient ascent on the LS eavesdropper's identification error")
    proj = project_on_fourier(P, paper, cfg["K"])
    starts = [coef_rand[0], proj / proj.abs().max()]
    return optimize(P, fourier_builder(P), [torch.stack(starts[:cfg["id_starts"]])], "id_ls", steps=cfg["id_steps"],
                    lr=cfg.get("id_lr", 0.05), log=log)


def design_game(P, cfg, candidates, log):
    """The alternating game against the learning attacker, started from the Fourier candidate with the
    smallest covert damage against a briefly trained aware attacker. Returns ``(game, scores, start)``."""
    log("optimized_game: designer vs learning attacker")
    scores = {}
    for nm, cc in candidates.items():
        ident = P.identifier()
        cam = fourier_builder(P)([cc])
        with torch.no_grad():
            explored = P.explore(cam)
        _, rec, data = explored
        ident.learn(data.without_camouflage_record(), rec, steps=cfg["game_id_steps"])
        with torch.no_grad():          # the same exploration: scored against the identifier it trained
            scores[nm] = float(P.metrics(cam, attacker="aware", identifier=ident, explored=explored)["damage"].value)
    start = min(scores, key=scores.get)
    log("game start candidates (covert damage): " + ", ".join(f"{k} {v:.4g}" for k, v in scores.items())
        + f"; starting from {start}")
    game = play_game(P, fourier_builder(P), [candidates[start].clone()], rounds=cfg["game_rounds"], lr=cfg["game_lr"],
                     id_steps=cfg["game_id_steps"], attack_steps=cfg["game_attack_steps"], log=log)
    return game, scores, start


def assess_all(P, cfg, cams, log):
    """Every design at evaluation accuracy against a fresh learning attacker; ``(results, figure objects)``."""
    results, objs = {}, {}
    for name in DESIGNS:
        t0 = time.perf_counter()
        r = assess_design(P, cams[name], identifier_steps=cfg["identifier_steps"], attack_steps=cfg["attack_steps"])
        objs[name] = r.pop("_objects")
        if cams[name] is not None:
            Fbar = time_average(cams[name], P)
            r["mean_F_norm2"] = float(torch.linalg.matrix_norm(Fbar, ord=2))
            r["mean_part_id_error"] = float(relative_error(P.A + P.B @ Fbar, P.A))
            objs[name]["Fbar"] = Fbar
        r["seconds"] = time.perf_counter() - t0
        results[name] = r
        t_det = "never" if r["detection_time"] is None else f"{r['detection_time']:.3g} s"
        log(f"{name:15s} sup|F| {r['sup_norm_F']:.5f}  E/E0 {r['energy_ratio']:.3f}  arrl {r['arrl_rel_error']:.1e}  "
            f"id_ls {r['attacker_id_error_ls']:.4f}  id_aware {r['attacker_id_error_aware']:.4f}  "
            f"d_cov {r['covert_damage']:.4g} (trained {r['covert_damage_trained']:.4g})  t_det {t_det}")
    return results, objs


def family_study(P, cfg, seed, log) -> dict:
    """The four families on objective (a): same Adam steps from seeded random starts, assessed like the designs."""
    if not cfg.get("families_steps"):
        return {}
    log("families: objective (a) with each family")
    m, n, K = P.m, P.n, cfg["K"]
    tg, tge = P.t_grid(), P.t_grid(P.substeps_eval)
    kwf = dict(t0=P.t0, T_window=P.T_explore)
    gf = torch.Generator().manual_seed(seed + 1)
    mlp0 = mlp_init(m, n, seed=seed + 1, batch_shape=(1,))
    keys = list(mlp0)
    specs = {
        "constant": ([torch.randn(1, m, n, generator=gf, **DT64)],
                     lambda ps, ex=False, grid=tg: ConstantCamouflage(ps[0], P.gamma, exact=ex)),
        "fourier": ([torch.randn(1, m, n, 2 * K + 1, generator=gf, **DT64)],
                    lambda ps, ex=False, grid=tg: FourierCamouflage(ps[0], P.gamma, grid, exact=ex, **kwf)),
        "piecewise_linear": ([torch.randn(1, 9, m, n, generator=gf, **DT64)],
                             lambda ps, ex=False, grid=tg: PiecewiseLinearCamouflage(ps[0], P.gamma, grid, exact=ex,
                                                                                     **kwf)),
        "mlp": ([mlp0[k] for k in keys],
                lambda ps, ex=False, grid=tg: MLPCamouflage(dict(zip(keys, ps)), m, n, P.gamma, grid, exact=ex, **kwf)),
    }
    families = {}
    for fam, (p0, build) in specs.items():
        res_f = optimize(P, build, p0, "id_ls", steps=cfg["families_steps"], lr=0.05)
        r = assess_design(P, build(res_f.best_params, True, tge), identifier_steps=cfg["identifier_steps"],
                          attack_steps=cfg["attack_steps"])
        r.pop("_objects")
        families[fam] = dict(start_id_error_ls=res_f.history[0]["objective"][0], best_id_error_ls_opt=res_f.best_value,
                             seconds=res_f.seconds, **{k: r[k] for k in (
                                 "sup_norm_F", "energy_ratio", "arrl_rel_error", "attacker_id_error_ls",
                                 "attacker_id_error_aware", "covert_damage", "aware_fit_residual")})
        log(f"  {fam:17s} id_ls {families[fam]['start_id_error_ls']:.4f} -> {r['attacker_id_error_ls']:.4f}  "
            f"id_aware {r['attacker_id_error_aware']:.4f}  d_cov {r['covert_damage']:.4g}")
    return families


def _fit_against(P, ident, eav, rec) -> dict:
    with torch.no_grad():
        mod = ident.fit(eav, rec)
        Gm = attack_gramians(P.A, P.B, P.K_model, mod.A, mod.B, P.Q, T_window=P.T_window, n_harmonics=P.n_harmonics,
                             dt=P.attack_dt_eval)
        cd = covert_damage(Gm.H_D, Gm.H_r, P.eps)
    return dict(mod=mod, id_error=float(relative_error(mod.A, P.A)), fit_residual=float(mod.residual),
                covert_damage=float(cd.value))


def smarter_study(P, cfg, cams, results, log) -> dict:
    """Which parts of each design can a smarter identifier remove? Identifiers with different time bases:
    the default learning one (12 sines, learned), a mismatched one (3 Legendre + 6 sines, learned), one with
    exactly the designer family's time basis (``cos, sin (pi k tau / T)``, ``k = 1..K``, constant excluded,
    not learned) and a polynomial one."""
    if not cfg["smarter"]:
        return {}
    log("smarter identifiers")
    bases = {"aware_default": (P.n_legendre, P.n_sines, True), "mismatched": (3, 6, True),
             "family_span": (0, 2 * cfg["K"], False), "polynomial": (4, 0, False)}
    smarter = {}
    for name in DESIGNS[1:]:
        _, rec, data = P.explore(cams[name], P.substeps_eval)
        eav = data.without_camouflage_record()
        row = {}
        for tag, (nl, ns, learn_basis) in bases.items():
            ident = AwareIdentifier(P.t0, P.T_explore, n_legendre=nl, n_sines=ns)
            if learn_basis:
                ident.learn(eav, rec, steps=cfg["identifier_steps"])
            f = _fit_against(P, ident, eav, rec)
            row[tag] = dict(n_legendre=nl, n_sines=ns, id_error=f["id_error"], fit_residual=f["fit_residual"],
                            covert_damage=f["covert_damage"],
                            max_real_eig=float(torch.linalg.eigvals(f["mod"].A).real.max()))
        if name == "paper" and P.K_explore is None:
            # The paper's own time basis (sin t, cos t): what is left is its constant part -0.3 * 0.02 I.
            ident = AwareIdentifier(P.t0, P.T_explore, n_legendre=0, n_sines=2)
            with torch.no_grad():
                ident.freq.fill_(1.0)
                ident.phase.copy_(torch.tensor([P.t0, P.t0 + math.pi / 2], **DT64))
            f = _fit_against(P, ident, eav, rec)
            row["paper_basis"] = dict(id_error=f["id_error"], fit_residual=f["fit_residual"],
                                      covert_damage=f["covert_damage"], predicted_id_error=float(relative_error(
                                          P.A - 0.006 * P.B @ torch.eye(P.m, P.n, **DT64), P.A)))
        row["ls"] = dict(id_error=results[name]["attacker_id_error_ls"],
                         covert_damage=results[name]["covert_damage_vs_ls"], fit_residual=results[name]["ls_fit_residual"])
        if isinstance(cams[name], FourierCamouflage):
            Fdc = (cams[name].scale[..., None, None] * cams[name].coef[..., 0]).reshape(P.m, P.n)
            row["dc_part_id_error"] = float(relative_error(P.A + P.B @ Fdc, P.A))
        row["mean_part_id_error"] = results[name]["mean_part_id_error"]
        smarter[name] = row
    return smarter


def acceptance(P, results, game) -> tuple:
    """The findings dict of results.json (``acceptance``) and the study's acceptance checks (``REQUIRED``)."""
    found = {
        "iss_respected": all(results[k]["sup_norm_F"] <= P.gamma * (1 + ISS_RTOL) for k in DESIGNS if k != "none"),
        "arrl_exact": all(results[k]["arrl_rel_error"] <= ARRL_TOL for k in DESIGNS),
        "optimized_id_largest_id_error_ls": max(DESIGNS, key=lambda k: results[k]["attacker_id_error_ls"])
        == "optimized_id",
        "optimized_game_smallest_covert_damage": min(DESIGNS, key=lambda k: results[k]["covert_damage"])
        == "optimized_game",
        "game_settled": game.settled,
    }
    sup = max(DESIGNS, key=lambda k: results[k]["sup_norm_F"])
    arrl = max(DESIGNS, key=lambda k: results[k]["arrl_rel_error"])
    checks = {"iss_respected": check(found["iss_respected"], f"largest sup ||F(t)||_2 = {results[sup]['sup_norm_F']:.6g}"
                                     f" ({sup}), bound gamma = {P.gamma:.6g} (relative tolerance {ISS_RTOL:g})"),
              "arrl_exact": check(found["arrl_exact"], f"largest ARRL gain error {results[arrl]['arrl_rel_error']:.2e} "
                                  f"({arrl}), required <= {ARRL_TOL:g}")}
    return found, checks


# ----------------------------------------------------------------------------------------------- nonlinear grid
def nonlinear_config(quick: bool) -> dict:
    """The assessment of the designs on the nonlinear grid (arrl_torch.design.nonlinear.assess_nonlinear).

    Full: the designs' own exploration (800 samples, 8 s) at 20 RK4 substeps (the linear study's evaluation
    accuracy), the whole attack window at 0.01 s with 2 substeps, 200 noisy runs of the chi-square test. Quick (a
    smoke run of about 3 s of CPU: the nonlinear grid costs about 1 ms per RK4 stage): 3 s of exploration at 2
    substeps (the probe's 200 rad/s top sine is then resolved with omega h = 1: the learned gain is tens of
    percent off; at 2.5 s the learner stops), no single-run learning, the first second of the attack window at 0.05 s,
    no noise study."""
    if quick:
        return dict(n_samples=300, substeps=2, attack_dt=0.05, attack_substeps=1, attack_horizon=1.0, single=False,
                    n_t_bound=500, attack_energy=1e-3, noise_level=1e-3, n_noise_runs=0, false_alarm=0.01)
    return dict(n_samples=None, substeps=20, attack_dt=0.01, attack_substeps=2, attack_horizon=None, single=True,
                n_t_bound=2000, attack_energy=1e-3, noise_level=1e-3, n_noise_runs=200, false_alarm=0.01)


def nonlinear_study(P, cams, results, quick: bool, seed: int, log) -> tuple[dict, dict]:
    """The designs on the nonlinear Kundur grid (``results.json`` key ``nonlinear``); ``({}, {})`` on the
    consensus network (it has no nonlinear model). ``cams`` holds every name of ``NONLINEAR_DESIGNS`` (the
    Stackelberg design: ``run_certified``'s ``stackelberg_camouflage``); ``results`` the linear study's entries of
    the designs it assessed (for the others the linear LS eavesdropper error is measured here, :func:`linear_ls_numbers`).
    Returns ``(entry, figure objects)``."""
    if P.K_explore is None:
        return {}, {}
    import warnings
    from arrl_torch.errors import AccuracyWarning, ConditioningWarning
    from arrl_torch.systems.kundur import KundurGrid
    ncfg = nonlinear_config(quick)
    log("nonlinear grid: the designs explored with an antithetic probe pair, learned, eavesdropped, attacked")
    t0, c0 = time.perf_counter(), time.process_time()
    K_ref, ref = reference_gain(P, quick)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConditioningWarning)
        warnings.simplefilter("always", AccuracyWarning)
        out = assess_nonlinear(KundurGrid(), P, {k: cams[k] for k in NONLINEAR_DESIGNS}, seed=seed,
                               on_violation="flag", K_reference=K_ref, **ncfg)
    objs = out.pop("_objects")
    out["learner_warnings"] = sorted({f"{w.category.__name__}: {w.message}" for w in caught
                                      if issubclass(w.category, (ConditioningWarning, AccuracyWarning))})
    out["config"] = ncfg
    out["reference"] = ref
    out["linear"] = {k: dict(attacker_id_error_ls=results[k]["attacker_id_error_ls"],
                             arrl_rel_error=results[k]["arrl_rel_error"],
                             detection_time=results[k]["detection_time"]) if k in results
                     else linear_ls_numbers(P, cams[k]) for k in NONLINEAR_DESIGNS}
    out["seconds"], out["cpu_seconds"] = time.perf_counter() - t0, time.process_time() - c0
    for k, r in out["designs"].items():
        log(f"  {k:15s} K err {_g(r['reduced_arrl_K_error'])} (single run {_g(r['reduced_arrl_K_error_single'])})  "
            f"eavesdropper {r['eavesdropper_error']:.4g} (linear study {out['linear'][k]['attacker_id_error_ls']:.4g})  "
            f"detected {r['attack_detected']} at {_g(r['detection_time_s'])} s  ISS margin {r['iss_margin']:.4f}")
    return out, objs


def linear_ls_numbers(P, cam) -> dict:
    """The linear study's LS eavesdropper error of a design it did not assess (the same exploration and formula
    as :func:`arrl_torch.design.assess_design`); ``arrl_rel_error`` and ``detection_time`` None (not measured:
    the learner and the attack would double the cost of this entry)."""
    from arrl_torch import identify_ls
    from arrl_torch.metrics import attacker_id_error
    with torch.no_grad():
        _, _, data = P.explore(cam, P.substeps_eval)
        A_ls = identify_ls(data.without_camouflage_record()).A
    return dict(attacker_id_error_ls=float(attacker_id_error(A_ls, P.A).sum()), arrl_rel_error=None,
                detection_time=None)


def reference_gain(P, quick: bool) -> tuple[torch.Tensor, str]:
    """The LQR gain of the linearisation from outside the package: control.lqr (full run), or scipy's Riccati
    solver in --quick (importing python-control costs about 2 s of CPU); ``(K, what)``."""
    K = lqr_gain(P.A, P.B, P.Q, P.R, scipy=quick)
    what = "scipy.linalg.solve_continuous_are" if quick else "control.lqr"
    return torch.as_tensor(K, **DT64), f"{what} on the linearisation"


def _g(v) -> str:
    return "n/a" if v is None else f"{v:.3g}"


QUICK_FRONTIER = (0.5, 1.0, 2.0)       # --quick: budgets as multiples of gamma


def designer_frontier(P, ccfg: dict, quick: bool, seed: int, log) -> tuple[dict, dict]:
    """The designer's frontier: damage per family against the budget gamma and the exploration energy.

    Full run: the certified (model-free) damage of ``frontier`` (experiments/_camouflage_certified.py) at the
    budgets of ``cert_config``. --quick (or a configuration without budgets on the grid): the same two-draw secrets
    per family at three budgets with the class best response (``certified_damage(model_free=False)``, no ascent) in
    place of the model-free bound, which costs seconds per point; not on the grid in --quick (0.7 s of CPU per point
    there). Returns ``(rows per family, what was computed)``.
    """
    if ccfg.get("frontier") and not quick:
        return frontier(P, ccfg, coupling_mask(P), seed, log), dict(budgets=list(ccfg["frontier"]),
                                                                     quantity="certified")
    if P.K_explore is not None:
        return {}, dict(budgets=[], quantity=None)
    from arrl_torch.design.certified import SecretCamouflage, certified_damage
    log("frontier (quick): class best response against gamma per family")
    tg = P.t_grid()
    C, parts = frontier_parts(P, coupling_mask(P), seed)      # the secrets of the full run's frontier
    out = {}
    for fam, tp in parts.items():
        rows = []
        for k in QUICK_FRONTIER:
            sec = SecretCamouflage(torch.cat([C, -C]) * 2.0, tp, k * P.gamma, tg, exact=True)
            with torch.no_grad():
                cert = certified_damage(P, sec.secrets, steps=0, attack_dt=ccfg.get("attack_dt"), model_free=False)
                _, _, data = P.explore(sec)
            er = float(P.constraints(data).energy_ratio.mean())
            rows.append(dict(gamma=k * P.gamma, certified=None, class_best_response=cert.best_response,
                             energy_ratio=er, unresolved_reason=None))
            log(f"  {fam:17s} gamma {k * P.gamma:.4g}  class best response {cert.best_response:.4g}  E/E0 {er:.3f}")
        out[fam] = rows
    return out, dict(budgets=list(QUICK_FRONTIER), quantity="class_best_response")


# ----------------------------------------------------------------------------------------------- main
def parse_args(argv=None):
    p = make_parser(__doc__.splitlines()[0], default_out="results/camouflage")
    p.add_argument("--system", choices=("consensus", "kundur"), default="consensus")
    p.add_argument("--gamma", type=float, default=None, help="ISS bound (default: the paper's)")
    p.add_argument("--eps", type=float, default=None,
                   help="residual-energy threshold of the detector (default 1e-3 consensus, 1.0 kundur: a unit-energy "
                        "attack on the AVR references moves the grid's states by orders of magnitude more)")
    p.add_argument("--report-only", action="store_true", help="re-render report.md from DIR/results.json")
    p.add_argument("--sweep-seeds", type=int, default=0, metavar="N",
                   help="sweep mode: run every design for N seeds (and each --sweep-gammas budget) through "
                        "arrl_torch.sweep; writes DIR/table.jsonl and a summary instead of the single-design study")
    p.add_argument("--sweep-gammas", type=float, nargs="+", default=None, metavar="SCALE",
                   help="sweep mode: budgets as multiples of the paper's gamma (default 1)")
    add_sweep_arguments(p)
    args = p.parse_args(argv)
    if args.sweep_gammas and not args.sweep_seeds:
        p.error("--sweep-gammas: give --sweep-seeds N as well (the number of seeds per budget)")
    if args.eps is None:
        args.eps = 1e-3 if args.system == "consensus" else 1.0
    return args


def make_designs(P, cfg, seed, out, log):
    """All six designs (``none`` and ``paper`` fixed, four optimised or seeded in order, one generator); the
    parameters go to ``out/params.pt``. Returns ``(cams, optimiser results, game start)``."""
    g = torch.Generator().manual_seed(seed)
    cams = {"none": None, "paper": paper_design(P)}
    cams["constant"], res_c = design_constant(P, cfg, g, log)
    mask = coupling_mask(P)[..., None]
    coef_rand = torch.randn(1, P.m, P.n, 2 * cfg["K"] + 1, generator=g, **DT64) * mask
    build_eval = fourier_builder(P, exact=True, substeps=P.substeps_eval)
    cams["random_fourier"] = build_eval([coef_rand])
    res_id = design_optimized_id(P, cfg, coef_rand, cams["paper"], log)
    cams["optimized_id"] = build_eval(res_id.best_params)
    params = dict(constant=res_c.best_params, random_fourier=[coef_rand], optimized_id=res_id.best_params)
    with atomic_path(out / "params.pt") as tmp:
        torch.save(params, tmp)
    c_const = torch.zeros(1, P.m, P.n, 2 * cfg["K"] + 1, **DT64)
    c_const[..., 0] = res_c.best_params[0] * mask[..., 0]
    game, scores, start = design_game(P, cfg, {"constant": c_const, "random_fourier": coef_rand,
                                               "optimized_id": res_id.best_params[0]}, log)
    cams["optimized_game"] = build_eval(game.best_params)
    with atomic_path(out / "params.pt") as tmp:
        torch.save(dict(params, optimized_game=game.best_params), tmp)
    return cams, dict(constant=res_c, optimized_id=res_id, game=game), dict(scores=scores, start=start)


def main(argv=None):
    args = parse_args(argv)
    set_threads(args.threads)
    keep_freed_memory()
    if args.report_only:
        return rerender(args)
    if args.sweep_seeds:
        return sweep_study(args)
    out, log, cfg = prepare_out(args.out), Progress(), config(args.quick, args.system)
    t_total = time.perf_counter()
    kw = problem_kw(cfg, args.eps)
    P = design_problem(args.system, **kw, **({} if args.gamma is None else dict(gamma=args.gamma)))
    log(f"{P.name}: n={P.n}, m={P.m}, gamma={P.gamma:.6g}, eps={P.eps:g}, E_none={P.energy_none:.4g}, "
        f"cond_none={P.cond_none:.4g}")
    cams, opt, game_start = make_designs(P, cfg, args.seed, out, log)
    game = opt["game"]
    results, objs = assess_all(P, cfg, cams, log)
    families = family_study(P, cfg, args.seed, log)
    smarter = smarter_study(P, cfg, cams, results, log)
    found, checks = acceptance(P, results, game)
    ccfg = cert_config(args.quick, args.system)
    cert = run_certified(P, cams, ccfg, coupling_mask(P), log)
    sysname = "consensus" if P.K_explore is None else "kundur"
    checks["learned_below_certified"], game_check = certified_checks(P, cert)
    found["learned_below_certified"] = checks["learned_below_certified"]["passed"]
    found["stackelberg_settled"] = game_check["passed"]
    t_front, c_front = time.perf_counter(), time.process_time()
    front, front_what = designer_frontier(P, ccfg, args.quick, args.seed, log)
    t_front, c_front = time.perf_counter() - t_front, time.process_time() - c_front
    nonlin, nonlin_objs = nonlinear_study(P, cams | {"stackelberg": cert["stackelberg_camouflage"]}, results,
                                          args.quick, args.seed, log)
    total = time.perf_counter() - t_total
    hist = dict(constant=opt["constant"].history, optimized_id=opt["optimized_id"].history, game=game.log)
    captions = figures(out, P, cams, objs, hist, game, cert["stackelberg"], front)
    captions.update(nonlinear_figure(out, P, nonlin, nonlin_objs))
    payload = dict(system=P.name, gamma=P.gamma, eps=P.eps, quick=args.quick, config=cfg,
                   setup={k: getattr(P, k) for k in SETUP_FIELDS} | dict(substeps_opt=P.substeps),
                   designs=results, acceptance=found, acceptance_checks=checks, smarter_identifiers=smarter,
                   families=families, histories=hist, game_settled=game.settled, game_start=game_start,
                   certified={sysname: cert["certified"]}, learned_damage={sysname: cert["learned_damage"]},
                   stackelberg={sysname: cert["stackelberg"]}, certified_details={sysname: cert["certified_details"]},
                   stackelberg_check=game_check, frontier=front, certified_config=ccfg, frontier_config=front_what,
                   nonlinear=nonlin,
                   timings=dict(total_seconds=total, frontier_seconds=t_front, frontier_cpu_seconds=c_front,
                                nonlinear_seconds=nonlin.get("seconds"), nonlinear_cpu_seconds=nonlin.get("cpu_seconds"),
                                **{k: v.seconds for k, v in opt.items()}), figures=list(captions), provenance=provenance())
    write_json(out / "results.json", payload)
    write_report(out / "report.md", report(P, payload, captions))
    log(f"done in {total:.1f} s -> {out}")
    return payload


@functools.lru_cache(maxsize=None)
def _default_gamma(system: str, quick: bool, eps: float) -> float:
    """The system's default ISS bound (the paper's), computed once per worker."""
    cfg = config(quick, system)
    return design_problem(system, **problem_kw(cfg, eps)).gamma


def design_cell(p: dict, seed: int) -> dict:
    """One (system, gamma_scale, draw): all designs, assessed. Returns ``{metric__design: number}``."""
    keep_freed_memory()                       # (in a Ray worker, its first cell sets it)
    cfg = config(p["quick"], p["system"])
    kw = problem_kw(cfg, p["eps"])
    P = design_problem(p["system"], **kw, gamma=_default_gamma(p["system"], p["quick"], p["eps"]) * p["gamma_scale"])
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        cams, _, game_start = make_designs(P, cfg, seed, pathlib.Path(tmp), lambda msg: None)
    results, _ = assess_all(P, cfg, cams, lambda msg: None)
    row = {"gamma": P.gamma, "game_start": game_start["start"], "seconds": time.perf_counter() - t0}
    for design, r in results.items():
        for k in METRICS:
            v = r.get(k)
            row[f"{k}__{design}"] = None if v is None else float(v)
    return row


def sweep_study(args):
    """``--sweep-seeds N [--sweep-gammas ...]``: the designs over seeds and budgets (experiments/_camouflage_sweep.py)."""
    out, log = prepare_out(args.out), Progress()
    payload = sweep_main(args, out, log, cell=importable(design_cell), designs=DESIGNS, arrl_tol=ARRL_TOL)
    payload["provenance"] = provenance()
    write_json(out / "results.json", payload)
    write_report(out / "report.md", sweep_report(payload).splitlines())
    log(f"sweep done -> {out}")
    return payload


def rerender(args):
    """Rebuild report.md from a finished run's results.json (no optimisation, no figures)."""
    import json
    out = pathlib.Path(args.out)
    r = json.loads((out / "results.json").read_text())
    P = design_problem("consensus" if r["system"].startswith("consensus") else "kundur", eps=r["eps"], gamma=r["gamma"],
                       substeps=2)
    if "acceptance_checks" not in r:                 # a results.json written before the checks existed
        r["acceptance_checks"] = acceptance(P, r["designs"], SimpleNamespace(settled=r["game_settled"]))[1]
    write_report(out / "report.md", report(P, r, {f: "" for f in r.get("figures", [])}))
    return r


if __name__ == "__main__":
    run(main, lambda r: f"{r.get('study', 'camouflage_design')} ({r['system']})")
