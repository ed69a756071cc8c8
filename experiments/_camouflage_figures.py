"""Figures of experiments/camouflage_design.py (designs, optimiser histories, attack trajectories)."""
from __future__ import annotations

import math

import numpy as np
import torch

from _plots import DIMENSIONLESS, Figures, integer_axis, positive, thin_stride, thinned_markers

DESIGNS = ("none", "paper", "constant", "random_fourier", "optimized_id", "optimized_game")
STYLE = {"paper": ("C0", "-", "o"), "constant": ("C1", "--", "s"), "random_fourier": ("C2", "-.", "^"),
         "optimized_id": ("C3", ":", "D"), "optimized_game": ("C4", (0, (5, 1, 1, 1)), "v")}
# the nonlinear grid's figure also shows the Stackelberg design (a separate table: STYLE's size spaces markers)
NONLINEAR_STYLE = {**STYLE, "none": ("k", "-", None), "stackelberg": ("C5", (0, (3, 1)), "P")}
MARKERS = ("o", "s", "^", "D", "v", "<", ">", "p", "h")
DAMAGE = r"covert damage $d(\varepsilon)$" + "\n" + r"($\int x^\top Q x\,dt$ per unit attack energy)"
ID_ERROR = r"LS identification error $\|\tilde A - A\|_F / \|A\|_F$ " + DIMENSIONLESS


def _values(cam, tg, P) -> torch.Tensor:
    F = cam.grid_values(tg) if hasattr(cam, "grid_values") else cam(tg)
    return F.reshape(-1, *F.shape[-3:])[0].detach().expand(tg.shape[0], P.m, P.n)


def _objectives(figs, hist, game):
    fig, ax = figs.new(1, 3, figsize=(15, 4))
    h = hist["optimized_id"]
    for i in range(len(h[0]["objective"])):
        ax[0].plot([r["step"] for r in h], [r["objective"][i] for r in h], marker="o", label=f"start {i + 1}")
    ax[0].set(xlabel="Adam step", ylabel=ID_ERROR, title="optimized_id: objective (a), maximise the LS error")
    ax[0].legend(title="multi-start")
    h = hist["constant"]
    ax[1].plot([r["step"] for r in h], [r["objective"][0] for r in h], marker="o", color="C1", label="constant design")
    ax[1].set(xlabel="Adam step", ylabel=DAMAGE, title="constant family: objective (b), minimise the covert damage")
    ax[1].legend()
    gl = game.log
    ax[2].plot([r["round"] for r in gl], [r["designer_objective"] for r in gl], marker="o",
               label=r"designer: best-response damage $d(\varepsilon)$")
    ax[2].plot([r["round"] for r in gl], [r["attacker_damage"] for r in gl], marker="s",
               label="attacker: its trained covert attack")
    ax[2].set(xlabel="game round", ylabel=DAMAGE,
              title="alternating game against the learning attacker (" + ("settled" if game.settled else
                                                                         "did not settle") + ")")
    ax[2].legend()
    for a in ax:
        integer_axis(a)
    return figs.save(fig, "objectives.png", "optimiser histories: the LS identification error of optimized_id per "
                     "start, the covert damage of the constant design, and the game's designer objective against the "
                     "attacker's trained damage per round")


def _traces(figs, P, cams):
    tg = P.t_grid(P.substeps_eval)
    t = tg.numpy()
    stride = thin_stride(len(t))              # the grid's 16,000 samples (Kundur) drawn as about 2,000, same markers
    fig, ax = figs.new(1, 3, figsize=(16, 4.2))
    ax[0].axhline(1.0, color="k", lw=2.5, alpha=0.25, zorder=0, label=rf"ISS bound $\gamma$ = {P.gamma:.4g}")
    for k, name in enumerate(DESIGNS[1:]):
        c, ls, mk = STYLE[name]
        y = torch.linalg.matrix_norm(_values(cams[name], tg, P), ord=2).numpy() / P.gamma
        every = (k * len(t) // (6 * len(STYLE)), max(1, len(t) // 6))      # staggered markers: no design hides
        idx, every = thinned_markers(y, stride, every)
        ax[0].plot(t[idx], y[idx], color=c, ls=ls, marker=mk, markevery=every, ms=5, label=name)
    ax[0].set(xlabel="t (s)", ylabel=r"$\|F(t)\|_2 \,/\, \gamma$ " + DIMENSIONLESS,
              title=r"ISS bound during exploration: $\|F(t)\|_2 \leq \gamma$")
    ax[0].legend(loc="lower left", ncol=2)
    for k, name in enumerate(("optimized_id", "optimized_game")):
        F = _values(cams[name], tg, P).numpy()
        amp = np.abs(F).max(0).ravel()
        top = [int(i) for i in np.argsort(-amp)[:9] if amp[i] > 0]
        for q, idx in enumerate(top):          # staggered markers: entries with equal traces stay visible
            i, j = divmod(idx, P.n)
            rows, every = thinned_markers(F[:, i, j], stride, (q * len(t) // 60, len(t) // 6))
            ax[1 + k].plot(t[rows], F[rows, i, j], lw=1, marker=MARKERS[q], ms=4, markevery=every,
                           label=f"$F_{{{i + 1},{j + 1}}}$")
        ax[1 + k].set(xlabel="t (s)", ylabel=r"entries $F_{ij}(t)$ (units of the gain $K$)",
                      title=f"{name}: the {len(top)} largest entries of F(t)")
        ax[1 + k].legend(ncol=3, loc="best")
    return figs.save(fig, "camouflage_traces.png", "left: ||F(t)||_2 / gamma of every design during exploration "
                     "(markers staggered so designs on the bound stay visible); middle, right: the largest entries of "
                     "the optimised couplings")


def _attack(figs, P, objs):
    grid = P.K_explore is not None
    kinds = (("greedy", "Lemma-1 attack (the model's most damaging)"),
             ("covert", r"best covert attack (residual energy $\leq \varepsilon$)"))
    ncol = 5 if grid else 3
    fig, ax = figs.new(2, ncol, figsize=(4.0 * ncol, 7.4), sharex=True, squeeze=False)
    for row, name in enumerate(("none", "optimized_game")):
        for k, (kind, title) in enumerate(kinds):
            s = objs[name][kind]
            tt = (P.T_attack + s["tau"]).numpy()
            x = s["x"].numpy()
            if grid:
                a = ax[row, 2 * k]
                for i in range(3):
                    a.plot(tt, np.degrees(x[:, i]), lw=1, label=rf"$\delta_{i + 2} - \delta_1$")
                a.set(ylabel="angle difference (deg)", title=f"{name}: {title}\nangles relative to G1")
                a.legend(loc="best")
                a = ax[row, 2 * k + 1]
                for i in range(4):
                    a.plot(tt, x[:, 3 + i] / (2 * math.pi), lw=1, label=f"G{i + 1}")
                a.set(ylabel=r"frequency deviation $\Delta f_i = \omega_i / 2\pi$ (Hz)",
                      title=f"{name}: {title}\nmachine frequencies")
                a.legend(loc="best", ncol=2)
            else:
                a = ax[row, k]
                for i in range(x.shape[-1]):
                    a.plot(tt, x[:, i], lw=1, label=f"$x_{i + 1}$")
                a.set(ylabel="attack-induced state x(t) (arb. units)", title=f"{name}: {title}")
                a.legend(loc="best", ncol=2)
        a = ax[row, -1]
        for kind, c, lab, lw, ls in (("greedy", "C3", "Lemma-1 attack", 3.0, "-"),
                                     ("covert", "C0", "best covert attack", 1.2, "--")):
            s = objs[name][kind]
            e = (s["r"] ** 2).sum(-1)
            tau = s["tau"]
            cum = torch.cat([e.new_zeros(1), torch.cumsum(0.5 * (e[1:] + e[:-1]) * (tau[1:] - tau[:-1]), 0)])
            a.semilogy((P.T_attack + tau).numpy(), positive(cum), color=c, lw=lw, ls=ls, alpha=0.8, label=lab)
        a.axhline(P.eps, color="k", ls="--", lw=0.8, label=rf"detector threshold $\varepsilon$ = {P.eps:g}")
        a.set(ylabel=r"residual energy $\int_{T_a}^{t} \|r\|_2^2\, d\tau$ (state units$^2$ s)",
              title=f"{name}: residual " + r"$r = \bar x - \bar x_{free}$")
        a.legend(loc="lower right")
    for a in ax[-1]:
        a.set_xlabel("t (s)")
    what = "angle differences (deg) and machine frequency deviations (Hz)" if grid else "the six states"
    return figs.save(fig, "attack_trajectories.png", "the attacker's Lemma-1 attack and its best covert attack against "
                     f"no camouflage (top) and optimized_game (bottom): {what} over the attack window, and the "
                     "residual energy seen by the detector against its threshold eps")


def _stackelberg(figs, stack):
    fig, ax = figs.new(1, 2, figsize=(11, 4))
    r = list(range(len(stack["gap_history"])))
    ax[0].plot(r, stack["damage_history"], marker="o", label="best-response (certified) damage")
    ax[0].set(xlabel="designer round", ylabel=DAMAGE, title="Stackelberg game: certified damage per round")
    ax[0].legend()
    gaps = [max(g, 1e-16) for g in stack["gap_history"]]
    ax[1].semilogy(r, gaps, marker="s", color="C3", label="exploitability gap")
    ax[1].semilogy(r, [0.01 * d for d in stack["damage_history"]], ls="--", color="k", label="1 % of the damage")
    ax[1].set(xlabel="designer round", ylabel="best response minus current attacker\n(same unit as the damage)",
              title="exploitability gap per round (gaps of 0 drawn at 1e-16)")
    ax[1].legend()
    for a in ax:
        integer_axis(a)
    return figs.save(fig, "stackelberg_gap.png", "the Stackelberg game: certified best-response damage and the "
                     "exploitability gap (best response minus the current attacker's damage) per designer round")


def _frontier(figs, front):
    certified = any(z["certified"] is not None for rows in front.values() for z in rows)
    key = "certified" if certified else "class_best_response"
    what = "certified (model-free) damage" if certified else "class best-response damage"
    fig, ax = figs.new(1, 2, figsize=(11, 4))
    for k, (fam, rows) in enumerate(front.items()):
        mk = MARKERS[k % len(MARKERS)]
        ok = [z.get("feasible", True) and z[key] is not None for z in rows]      # infeasible points left out
        y = [z[key] if o else np.nan for z, o in zip(rows, ok)]
        lab = fam if any(ok) else f"{fam} (no feasible point)"
        ax[0].plot([z["gamma"] for z in rows], y, marker=mk, label=lab)
        ax[1].plot([z["energy_ratio"] if o else np.nan for z, o in zip(rows, ok)], y, marker=mk, label=lab)
    vals = [z[key] for rows in front.values() for z in rows if z.get("feasible", True) and z[key] is not None]
    for a in ax:
        a.yaxis.get_major_formatter().set_useOffset(False)       # a flat frontier reads as flat
        if vals and max(vals) - min(vals) <= 1e-6 * max(abs(v) for v in vals):
            a.set_ylim(0.9 * min(vals), 1.1 * max(vals))
    ax[0].set(xlabel=r"ISS budget $\gamma$ (same unit as $F$)", ylabel=DAMAGE, title=f"{what} vs budget")
    ax[1].set(xlabel=r"exploration energy $E / E_{none}$ " + DIMENSIONLESS, ylabel=DAMAGE,
              title=f"{what} vs exploration energy")
    for a in ax:
        a.legend(title="family")
    return figs.save(fig, "frontier.png", f"the designer's frontier: {what} of a two-draw secret "
                     "(random constants +-C, one seeded time part per family) "
                     "against the budget gamma and the exploration energy, per family (points whose exploration breaks the "
                     "energy or conditioning constraint, or whose bound is unresolved, left out)"
                     + ("" if certified else " (--quick: the class best response, not the model-free bound)"))


def figures(out_dir, P, cams, objs, hist, game, stack=None, front=None) -> dict:
    """Every figure of the study; returns ``{file name: caption}``."""
    figs = Figures(out_dir)
    if stack is not None:
        _stackelberg(figs, stack)
    if front:
        _frontier(figs, front)
    _objectives(figs, hist, game)
    _traces(figs, P, cams)
    _attack(figs, P, objs)
    return figs.captions


def _headroom(ax, factor: float = 30.0) -> None:
    """Room above the tallest bar of a log axis for the legend."""
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo, hi * factor)


def nonlinear_figure(out_dir, P, nonlin: dict, objs: dict) -> dict:
    """The designs on the nonlinear grid (``results.json`` key ``nonlinear``); ``{}`` when there is none."""
    if not nonlin:
        return {}
    figs = Figures(out_dir)
    rows = nonlin["designs"]
    names = list(rows)
    xs = np.arange(len(names))
    fig, ax = figs.new(1, 4, figsize=(19, 4.4))
    w = 0.38
    for k, (key, lab) in enumerate((("reduced_arrl_K_error", "antithetic pair (+u0, -u0)"),
                                    ("reduced_arrl_K_error_single", "one exploration (+u0)"))):
        v = [rows[d][key] for d in names]
        ax[0].bar(xs + (k - 0.5) * w, [np.nan if z is None else z for z in v], w, label=lab, color=f"C{k}")
        fails = [rows[d].get(key.replace("K_error", "failure")) for d in names]
        for i, z in enumerate(v):
            if z is None and fails[i]:
                ax[0].annotate("learner stopped", (xs[i] + (k - 0.5) * w, 0.03), xycoords=("data", "axes fraction"),
                               ha="center", va="bottom", fontsize=7, rotation=90)
    ax[0].set_yscale("log")
    ref = nonlin.get("reference", "the LQR gain of the linearisation").split(" on the")[0]
    ax[0].set(ylabel=r"reduced ARRL gain error $\|K - K^*\|_F / \|K^*\|_F$ " + DIMENSIONLESS,
              title=f"learner on the nonlinear grid\n(K* from {ref} on the linearisation)")
    _headroom(ax[0])
    ax[0].legend(loc="upper center", ncol=2, fontsize=6.5)
    lin = nonlin.get("linear", {})
    for k, (vals, lab) in enumerate((([rows[d]["eavesdropper_error"] for d in names], "nonlinear record (pair)"),
                                     ([rows[d]["eavesdropper_error_single"] for d in names], "nonlinear record (+u0)"),
                                     ([lin.get(d, {}).get("attacker_id_error_ls", np.nan) for d in names],
                                      "linearised model (design study)"))):
        ax[1].bar(xs + (k - 1) * 0.27, [np.nan if v is None else max(v, 1e-16) for v in vals], 0.27, label=lab,
                  color=f"C{k + 2}")
    ax[1].set_yscale("log")
    ax[1].set(ylabel=ID_ERROR, title="the LS eavesdropper's model error")
    _headroom(ax[1])
    ax[1].legend(loc="upper center", ncol=2, fontsize=6.5)
    att = objs.get("attack") or {}
    if att:
        t = att["t"].numpy()
        for j, d in enumerate(att["names"]):
            c, ls, mk = NONLINEAR_STYLE.get(d, ("k", "-", None))
            ax[2].semilogy(t, positive(att["residual_energy"][j]), color=c, ls=ls, label=d)
        ax[2].axhline(att["threshold"], color="k", ls="--", lw=0.8,
                      label=rf"threshold $\varepsilon E_a$ = {att['threshold']:.3g}")
    ax[2].set(xlabel="time since the attack start (s)",
              ylabel=r"residual energy $\int_0^t \|r\|_2^2\,d\tau$ (state units$^2$ s)",
              title=f"covert attack on the nonlinear grid (energy {nonlin['setup']['attack_energy']:g})")
    ax[2].legend(loc="lower right", ncol=2)
    ax[3].bar(xs - 0.2, [rows[d]["iss_ratio"] for d in names], 0.4, color="C1",
              label=r"$\max_t \|\psi(t)\|_2 / (\gamma \|z(t)\|_2)$ on the trajectory")
    ax[3].bar(xs + 0.2, [rows[d]["sup_norm_F"] / P.gamma for d in names], 0.4, color="C0",
              label=r"$\max_t \|F(t)\|_2 / \gamma$ on the RK4 stages")
    ax[3].axhline(1.0, color="k", ls="--", lw=1, label=rf"ISS bound $\gamma$ = {P.gamma:.4g}")
    ax[3].set(ylabel=r"ratio to the ISS bound " + DIMENSIONLESS, title="ISS bound on the nonlinear trajectories")
    ax[3].set_ylim(0, 1.35)
    ax[3].legend(loc="upper left", fontsize=6.5)
    for a in (ax[0], ax[1], ax[3]):
        a.set_xticks(xs)
        a.set_xticklabels(names, rotation=30, ha="right")
        a.set_xlabel("design")
    figs.save(fig, "nonlinear.png", "the designs (with the Stackelberg secret's first draw) on the nonlinear Kundur grid: the reduced ARRL's gain error (antithetic "
              "pair and one exploration), the LS eavesdropper's error from the nonlinear record against the "
              "linearised study's, the residual energy of each eavesdropper's covert attack run on the nonlinear "
              "grid against the detector threshold, and the ISS ratio on the nonlinear trajectories")
    return figs.captions
