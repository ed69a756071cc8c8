"""Figures of experiments/camouflage_design.py (designs, optimiser histories, attack trajectories)."""
from __future__ import annotations

import math

import numpy as np
import torch

from _plots import DIMENSIONLESS, Figures, integer_axis, positive, thin_stride, thinned_markers

DESIGNS = ("none", "paper", "constant", "random_fourier", "optimized_id", "optimized_game")
STYLE = {"paper": ("C0", "-", "o"), "constant": ("C1", "--", "s"), "random_fourier": ("C2", "-.", "^"),
         "optimized_id": ("C3", ":", "D"), "optimized_game": ("C4", (0, (5, 1, 1, 1)), "v")}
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
    fig, ax = figs.new(1, 2, figsize=(11, 4))
    for k, (fam, rows) in enumerate(front.items()):
        mk = MARKERS[k % len(MARKERS)]
        ax[0].plot([z["gamma"] for z in rows], [z["certified"] for z in rows], marker=mk, label=fam)
        ax[1].plot([z["energy_ratio"] for z in rows], [z["certified"] for z in rows], marker=mk, label=fam)
    ax[0].set(xlabel=r"ISS budget $\gamma$ (same unit as $F$)", ylabel=DAMAGE, title="certified damage vs budget")
    ax[1].set(xlabel=r"exploration energy $E / E_{none}$ " + DIMENSIONLESS, ylabel=DAMAGE,
              title="certified damage vs exploration energy")
    for a in ax:
        a.legend(title="family")
    return figs.save(fig, "frontier.png", "the designer's frontier: certified covert damage of a two-draw secret "
                     "(random constants +-C, one seeded time part per family) "
                     "against the budget gamma and the exploration energy, per family")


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
