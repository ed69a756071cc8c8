"""The alternating game between the camouflage designer and a learning attacker (docs/theory.md, section 9)."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Optional

import torch

from .._optim import Adam
from ..attacks import train_stealthy_attack
from ..identify import AwareIdentifier
from ..errors import InfeasibleDesignError, ParameterError, ShapeError
from ..metrics import attacker_id_error
from ..signals import Camouflage
from .problem import DesignProblem

__all__ = ["GAME_OPTIMIZERS", "GameResult", "play_game"]

GAME_OPTIMIZERS = ("adam", "ngd")


@dataclass
class GameResult:
    """best_params : designer parameters of the best feasible round; best_value : its designer objective;
    log : per-round dicts; settled : bool; identifier : the attacker's identifier at the end; seconds."""

    best_params: list
    best_value: float
    log: list
    settled: bool
    identifier: AwareIdentifier
    seconds: float


def _ngd_step(params: list, lr: float) -> None:
    """Normalised gradient step of relative length ``lr`` (``F`` is invariant to the parameters' scale)."""
    with torch.no_grad():
        gn = math.sqrt(sum(float((p.grad ** 2).sum()) for p in params))
        pn = math.sqrt(sum(float((p ** 2).sum()) for p in params))
        if gn > 0:
            for p in params:
                p -= lr * pn / gn * p.grad


def play_game(problem: DesignProblem, build: Callable[[list], Camouflage], params: list, *, rounds: int = 12,
              lr: float = 0.01, id_steps: int = 10, attack_steps: int = 600, settle_rtol: float = 0.02,
              optimizer: str = "adam", log: Optional[Callable[[str], None]] = None) -> GameResult:
    """Alternating game between the camouflage designer and a learning attacker.

    Round ``k``: (1) exploration with the current camouflage; (2) the attacker adapts its identifier's
    basis to the recorded data (``id_steps`` Adam steps on its own fit residual) and refits
    ``(A~, B~)``; (3) it retrains its stealthy attack signal (warm-started primal-dual,
    ``attack_steps``); (4) the designer takes one Adam step (``optimizer="adam"``, learning rate ``lr``;
    or a normalised gradient step of relative length ``lr``, ``"ngd"``: measured worse, 1.81 vs 1.31 after
    30 rounds on the consensus case) *down* the exact covert damage
    ``d(eps)`` against the attacker's current identifier (its best response within the attack class,
    an upper bound of the trained signal's damage) plus the problem's constraint penalty
    (:meth:`DesignProblem.constraints`). Both objectives are logged. ``settled``: the designer's objective
    changed by less than ``settle_rtol`` (relative) over the last three rounds and the attacker's achieved
    damage is within ``settle_rtol`` of the best response.
    """
    if params[0].shape[0] != 1:
        raise ShapeError(f"params: the game plays one design (batch 1), got batch {params[0].shape[0]}")
    if optimizer not in GAME_OPTIMIZERS:
        raise ParameterError(f"optimizer: expected one of {GAME_OPTIMIZERS}, got {optimizer!r}")
    params = [p.detach().clone().requires_grad_(True) for p in params]
    opt = Adam(params, lr=lr)
    ident = problem.identifier()
    c_prev = mu_prev = None
    best_val, best_params, rows, scale = None, None, [], None
    t_start = time.time()
    for rnd in range(rounds + 1):
        _, rec, data = problem.explore(build(params))
        eav = data.without_camouflage_record()
        id_hist = ident.learn(eav, rec, steps=id_steps) if id_steps else []
        cons = problem.constraints(data)
        feasible = bool(cons.feasible.all())
        model = ident.fit(eav, rec)
        G, exact = problem.damage(model)
        atk = train_stealthy_attack(G.H_D, G.H_r, problem.eps, steps=attack_steps, init=c_prev, init_mu=mu_prev)
        if bool((atk.damage > 0).all()):
            c_prev, mu_prev = atk.c, atk.mu
        d = float(exact.value.detach().sum())
        row = dict(round=rnd, designer_objective=d, attacker_damage=float(atk.damage.sum()),
                   attacker_residual_energy=float(atk.residual_energy.sum()),
                   id_residual=float(model.residual.detach().sum()),
                   id_error_aware=float(attacker_id_error(model.A, problem.A).detach().sum()),
                   id_residual_start=id_hist[0] if id_hist else None,
                   energy_ratio=float(cons.energy_ratio.detach().sum()),
                   cond_ratio=float(cons.cond_ratio.detach().sum()), feasible=feasible, seconds=time.time() - t_start)
        rows.append(row)
        if feasible and (best_val is None or d < best_val):
            best_val, best_params = d, [p.detach().clone() for p in params]
        if log:
            log(f"  [game] round {rnd:3d}  designer d(eps) {d:.5g}  attacker {row['attacker_damage']:.5g}  "
                f"id err {row['id_error_aware']:.4f}  E/E0 {row['energy_ratio']:.3f}  ({row['seconds']:.0f} s)")
        if rnd == rounds:
            break
        if scale is None:
            scale = max(abs(d), 1e-12)
        loss = (exact.value / scale + cons.penalty).sum()
        for p in params:
            p.grad = None
        loss.backward()
        if not all(bool(torch.isfinite(p.grad).all()) for p in params):
            if log:
                log(f"  [game] round {rnd}: non-finite designer gradient, step skipped")
        elif optimizer == "adam":
            opt.step()
        else:
            _ngd_step(params, lr)
    ds = [r["designer_objective"] for r in rows[-3:]]
    settled = (max(ds) - min(ds) <= settle_rtol * max(abs(ds[-1]), 1e-12)) and (
        abs(rows[-1]["attacker_damage"] - rows[-1]["designer_objective"]) <= settle_rtol * abs(ds[-1]))
    if best_params is None:
        raise InfeasibleDesignError(f"play_game: no feasible round in {rounds + 1}; loosen the constraints "
                                    f"(energy_factor {problem.energy_factor}, cond_factor {problem.cond_factor}) "
                                    f"or lower lr ({lr})")
    return GameResult(best_params=best_params, best_value=best_val, log=rows, settled=settled, identifier=ident,
                      seconds=time.time() - t_start)
