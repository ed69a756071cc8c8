"""The certified worst case, the learned attackers against it and the Stackelberg game of
experiments/camouflage_design.py (docs/theory.md, section 14)."""
from __future__ import annotations

import torch

from arrl_torch.design import ConstantCamouflage, FourierCamouflage, MLPCamouflage, PiecewiseLinearCamouflage, mlp_init
from arrl_torch.design.certified import (LEARNED_ATTACKERS, SecretCamouflage, abscissa_cap, certified_damage,
                                         constant_part, design_grid_values, learned_damage, shrink_support, sign_secret_family,
                                         support_abscissa)
from arrl_torch.design.stackelberg import play_stackelberg, secret_builder

CERT_DESIGNS = ("none", "paper", "constant", "optimized_id", "optimized_game", "stackelberg")
GAP_TOL = 0.01             # the game has settled when its exploitability gap is below 1 % of the damage
# learned <= certified: the model-free bound (continuous time, exact flow) is above every learned attacker's
# number (RK4 Gramians on the attack grid) by the residual budget's worth of damage, far more than this slack.
LEARNED_RTOL = 1e-6
DT64 = dict(dtype=torch.float64)
STACKELBERG_DRAW = 0       # the Stackelberg secret's draw that run_certified hands back as its camouflage


def cert_config(quick: bool, system: str) -> dict:
    if quick:
        # A smoke run: one designer step, the coarse attack-window step 0.1 s on the consensus network (its loops are
        # slower than 11 rad/s) for the class numbers and the learned attackers; the model-free bound is grid-free,
        # in --quick with 8 golden-section steps on the multiplier and the escape tested at 12 times (a valid bound,
        # 0.03-0.13 % above the default's on both systems; its Riccati solves were most of the quick run's CPU at the
        # defaults 36 and 100; at 12 and 25 times the same multipliers pass the escape test, so the same bounds, for
        # every design's hypotheses of this configuration, at half the Riccati steps). The secrets are normalised, and the learned attackers' explorations run, at the
        # optimiser's 2 RK4 substeps (full run: the evaluation accuracy; on the grid its 20 substeps made these
        # explorations a third of the remaining time). The grid's attack window at 0.05 s (as its quick assessment,
        # experiments/camouflage_design.py `config`; 0.02 s made the window's Gramians half of this section's time).
        # The Stackelberg draw handed to the other studies is evaluated on whole grids (draw_on_grid; the same values
        # up to 1 ulp): time by time, the grid's 20-substep exploration of it took 2.5 s of CPU, an exploration on
        # the grid 0.4 s.
        return dict(cert_steps=0, game_rounds=1, br_steps=0, n_secret_pairs=1, attack_dt=0.1 if system == "consensus"
                    else 0.05, attackers=("ls",), frontier=(), model_free=dict(steps=12, iters=8), substeps=2,
                    draw_on_grid=True)
    return dict(cert_steps=10, game_rounds=30, br_steps=5, n_secret_pairs=2, attack_dt=None,
                attackers=tuple(LEARNED_ATTACKERS), frontier=(0.5, 1.0, 2.0))


def design_constant_part(P, name, cam):
    """The constant an identifier whose basis spans the design's time variation must leave in ``A~``."""
    if cam is None:
        return torch.zeros(P.m, P.n, **DT64)
    if isinstance(cam, FourierCamouflage):
        return (cam.scale[..., None, None] * cam.coef[..., 0]).reshape(P.m, P.n)
    if isinstance(cam, ConstantCamouflage):
        return cam(torch.tensor(0.0, **DT64)).reshape(P.m, P.n)
    tg = P.t_grid(P.substeps_eval)                # the paper's: the basis sin t, cos t
    vals = design_grid_values(cam, tg, (P.m, P.n))
    return constant_part(vals, torch.stack([torch.sin(tg), torch.cos(tg)], -1))


def run_certified(P, cams, ccfg, mask, log) -> dict:
    """``certified``, ``certified_details``, ``learned_damage`` and ``stackelberg`` entries of results.json, and
    the Stackelberg design itself: ``stackelberg_secret`` (the :class:`SecretCamouflage`, every draw) and
    ``stackelberg_camouflage`` (its draw ``STACKELBERG_DRAW``, a camouflage ``F(t) -> (m, n)`` like the other
    designs)."""
    sub = ccfg.get("substeps") or P.substeps_eval       # the secrets' grid and the learned attackers' explorations
    tg = P.t_grid(sub)
    secrets, support = {}, {}
    cap = abscissa_cap(P)
    for name in CERT_DESIGNS[:-1]:
        # the admissible support (14.4): the sign secret's constants shrunk until every alternative plant
        # A + B (E_i - E_j) has abscissa <= cap (rho = 1: the design's own sign secret is admissible)
        make = sign_secret_family(cams[name], design_constant_part(P, name, cams[name]), P.gamma, tg)
        free = float(support_abscissa(P, make(1.0).secrets))
        secrets[name], rho, a = shrink_support(P, make, cap=cap)
        support[name] = dict(cap=cap, shrink=rho, abscissa=a, abscissa_unconstrained=free)
    # The Stackelberg design: pairs +-C of random masked constants and a small shared harmonic part.
    g = torch.Generator().manual_seed(7)
    C = torch.randn(ccfg["n_secret_pairs"], P.m, P.n, generator=g, **DT64) * mask
    H = 0.1 * torch.randn(P.m, P.n, 4, generator=g, **DT64) * mask[..., None]
    log("stackelberg: the designer's secret against the certified best response")
    game = play_stackelberg(P, secret_builder(P, mask), [torch.cat([C, -C]), H], rounds=ccfg["game_rounds"],
                            br_steps=ccfg["br_steps"], attack_dt=ccfg["attack_dt"], tol=GAP_TOL, cap=cap, log=log)
    # the exact normalisation of the final design can move its abscissa: project it again
    build_eval = secret_builder(P, mask, exact=True, substeps=sub)
    secrets["stackelberg"], rho, a = shrink_support(P, lambda r: build_eval([game.params[0] * r, *game.params[1:]]),
                                                    cap=cap)
    support["stackelberg"] = dict(cap=cap, shrink=rho, abscissa=a, abscissa_unconstrained=None)
    certified, details, learned = {}, {}, {}
    attackers = {k: LEARNED_ATTACKERS[k] for k in ccfg["attackers"]}
    for name in CERT_DESIGNS:
        cert = certified_damage(P, secrets[name].secrets, steps=ccfg["cert_steps"], attack_dt=ccfg["attack_dt"],
                                model_free_options=ccfg.get("model_free"))
        # An unresolved certificate is a finding (its reason in certified_details), not a number.
        certified[name] = cert.value if cert.resolved else None
        details[name] = dict(cert.as_dict(), n_draws=secrets[name].N, support=support[name])
        ld = learned_damage(P, secrets[name], attackers=attackers, substeps=sub,
                            attack_dt=ccfg["attack_dt"])
        learned[name] = {k: (v["damage"] if "damage" in v else None) for k, v in ld.items()}
        details[name]["learned"] = ld
        log(f"  {name:15s} support abscissa {support[name]['abscissa']:.3g} (shrink {support[name]['shrink']:.3g}, cap "
            f"{cap:.3g})  certified {cert.value:.4g}{'' if cert.resolved else ' UNRESOLVED'} (model-free; class best response {cert.best_response:.4g}, "
            f"draw-independent attack {cert.lower:.4g})  learned "
            + ", ".join(f"{k} {v:.4g}" if v is not None else f"{k} failed" for k, v in learned[name].items()))
    stack = dict(gap_history=game.gap_history, damage_history=game.damage_history, settled=game.settled,
                 stop_reason=game.stop_reason, stationarity_history=game.stationarity_history,
                 stale_gap_history=game.stale_gap_history, cap=game.cap,
                 log=game.log, seconds=game.seconds)
    # The designed camouflage itself, for the studies that run it on another plant (the nonlinear grid): the
    # secret's first draw, F_0(t) = s (C_0 + H(t)) (every draw is within gamma; the defender runs one of them).
    return dict(certified=certified, certified_details=details, learned_damage=learned, stackelberg=stack,
                stackelberg_secret=secrets["stackelberg"],
                stackelberg_camouflage=secrets["stackelberg"].draw(STACKELBERG_DRAW, on_grid=ccfg.get("draw_on_grid", False)))


def certified_checks(P, c: dict) -> tuple[dict, dict]:
    """(required check: every learned attacker <= certified; finding: the game settled, its final gap below 1 %
    and the designer stationary)."""
    det = c["certified_details"]
    worst = max(((d, a, v / c["certified"][d]) for d in CERT_DESIGNS for a, v in c["learned_damage"][d].items()
                 if v is not None and c["certified"][d] is not None and c["certified"][d] > 0), key=lambda z: z[2],
                default=("none", "-", 0.0))
    ok = worst[2] <= 1 + LEARNED_RTOL
    learned = dict(passed=bool(ok), detail=f"largest learned / certified = {worst[2]:.6g} ({worst[1]} on {worst[0]}), "
                   f"required <= 1 + {LEARNED_RTOL:g} (designs with a numerically unresolved certificate excluded: "
                   + (", ".join(d for d in CERT_DESIGNS if not det[d].get("resolved", True)) or "none") + ")")
    s = c["stackelberg"]
    gap, dmg = s["gap_history"][-1], s["damage_history"][-1]
    game = dict(passed=bool(s["settled"]), detail=f"settled (gap < {GAP_TOL:.0%} of the damage and the designer "
                f"stationary in Goldstein's sense, docs/theory.md, section 14): {'yes' if s['settled'] else 'no'} ({s['stop_reason']}); "
                f"final exploitability gap {gap:.4g} = {gap / max(dmg, 1e-300):.3%} of the best-response damage "
                f"{dmg:.4g} after {len(s['gap_history']) - 1} designer steps; gap per round: "
                + ", ".join(f"{z:.3g}" for z in s["gap_history"]) + "; damage per round: "
                + ", ".join(f"{z:.5g}" for z in s["damage_history"]) + "; Goldstein stationarity per round: "
                + ", ".join("-" if z is None else f"{z:.3g}" for z in s["stationarity_history"]))
    return learned, game


def frontier(P, ccfg, mask, seed, log) -> dict:
    """Certified damage of a two-draw secret per family against the ISS budget and the exploration energy."""
    if not ccfg["frontier"]:
        return {}
    log("frontier: certified damage against gamma per family")
    tg = P.t_grid()
    C, parts = frontier_parts(P, mask, seed)
    out = {}
    gamma0, cap = P.gamma, abscissa_cap(P)
    for fam, tp in parts.items():
        rows = []
        for k in ccfg["frontier"]:
            # the admissible support (14.4), as for the designs: the constants +-2C shrunk by rho until every
            # alternative plant A + B (E_i - E_j) meets the abscissa cap, at the scale of rho = 1 (a shrunk secret
            # uses less than the budget; with both signs drawn its sup stays within gamma)
            full = SecretCamouflage(torch.cat([C, -C]) * 2.0, tp, k * gamma0, tg, exact=True)

            def make(rho, full=full, tp=tp, k=k):
                sec = SecretCamouflage(torch.cat([C, -C]) * (2.0 * rho), tp, k * gamma0, tg, exact=True)
                if float(sec.scale) > float(full.scale):
                    sec.scale = full.scale.clone()
                return sec
            sec, rho, a = shrink_support(P, make, cap=cap)
            cert = certified_damage(P, sec.secrets, steps=0, attack_dt=ccfg["attack_dt"])
            with torch.no_grad():                     # the real explorations, one per draw
                _, _, data = P.explore(sec)
                cons = P.constraints(data)
                er = float(cons.energy_ratio.mean())
                feasible = bool(cons.feasible.all())
            rows.append(dict(gamma=k * gamma0, certified=cert.value if cert.resolved else None, energy_ratio=er,
                             feasible=feasible, shrink=rho, support_abscissa=a, cap=cap,
                             class_best_response=cert.best_response, unresolved_reason=cert.unresolved_reason))
            log(f"  {fam:17s} gamma {k * gamma0:.4g}  shrink {rho:.3g}  certified {cert.value:.4g}"
                f"{'' if cert.resolved else ' UNRESOLVED'}  E/E0 {er:.4g}{'' if feasible else ' (infeasible)'}")
        out[fam] = rows
    return out


def frontier_parts(P, mask, seed: int) -> tuple[torch.Tensor, dict]:
    """The frontier's secrets per family (seeded, generator ``seed + 11``): ``(C (1, m, n), {family: shared time
    part})``, the draws ``+-2 C`` of the masked random constant and one seeded time part per family on the
    optimiser's exploration grid (:class:`RawTimePart`; ``None`` for the constant family): a Fourier series of 3
    harmonics without its constant term, 9 piecewise-linear knots, an MLP (:func:`mlp_init`, seed ``seed + 11``)."""
    tg = P.t_grid()
    m, n = P.m, P.n
    g = torch.Generator().manual_seed(seed + 11)
    C = torch.randn(1, m, n, generator=g, **DT64) * mask
    kwf = dict(t0=P.t0, T_window=P.T_explore)
    mlp0 = mlp_init(m, n, seed=seed + 11)
    coef = torch.randn(1, m, n, 7, generator=g, **DT64) * mask[..., None]
    coef[..., 0] = 0
    parts = {"constant": None, "fourier": FourierCamouflage(coef, 1.0, tg, **kwf),
             "piecewise_linear": PiecewiseLinearCamouflage(torch.randn(1, 9, m, n, generator=g, **DT64) * mask, 1.0,
                                                           tg, **kwf),
             "mlp": MLPCamouflage(mlp0, m, n, 1.0, tg, **kwf)}
    return C, {fam: None if fc is None else RawTimePart(fc, m, n) for fam, fc in parts.items()}


class RawTimePart:
    """The raw values of a family, ``(m, n)`` / ``(T, m, n)``: the shared time part of a SecretCamouflage."""

    def __init__(self, fc, m, n):
        self.fc, self.m, self.n = fc, m, n

    def raw(self, t):
        return self.fc.raw(t).reshape(self.m, self.n)

    def raw_grid(self, t_grid):
        return self.fc.raw_grid(t_grid).reshape(t_grid.shape[0], self.m, self.n)
