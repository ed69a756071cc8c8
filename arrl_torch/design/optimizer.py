"""Adam on a family's parameters for one design objective, with the constraint penalties (docs/theory.md, section 9)."""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Optional

import torch

from .._optim import Adam
from ..identify import AwareIdentifier
from ..errors import InfeasibleDesignError, ParameterError
from ..signals import Camouflage
from .problem import DesignProblem

__all__ = ["OBJECTIVES", "OptimResult", "optimize"]

# (a) maximise the LS identification error; (b) minimise the covert damage against the LS or the aware attacker.
OBJECTIVES = ("id_ls", "damage_ls", "damage_aware")


@dataclass
class OptimResult:
    """best_params : list of tensors (batch element of the best feasible iterate, batch dim kept = 1);
    best_value : float; history : list of per-step dicts (objective per batch element, constraints);
    seconds : wall time."""

    best_params: list
    best_value: float
    history: list
    seconds: float


def _pick(params: list, idx: int) -> list:
    return [p.detach()[idx:idx + 1].clone() for p in params]


def optimize(problem: DesignProblem, build: Callable[[list], Camouflage], params: list, objective: str, *,
             steps: int = 30, lr: float = 0.05, identifier: Optional[AwareIdentifier] = None,
             log: Optional[Callable[[str], None]] = None) -> OptimResult:
    """Adam on the camouflage parameters for one objective, plus the problem's constraint penalty.

    ``objective``: ``"id_ls"`` (maximise objective (a)) or ``"damage_ls"`` / ``"damage_aware"`` (minimise
    objective (b) against that attacker; ``"damage_aware"`` needs ``identifier``, whose basis stays fixed
    here). ``params`` carry a leading batch dimension: several starts are optimised at once and the best
    *feasible* iterate over all of them is returned (:class:`~arrl_torch.InfeasibleDesignError` if none is).
    """
    if objective not in OBJECTIVES:
        raise ParameterError(f"objective: expected one of {OBJECTIVES}, got {objective!r}")
    if objective == "damage_aware" and identifier is None:
        raise ParameterError("objective 'damage_aware' needs identifier (an AwareIdentifier), got None")
    params = [p.detach().clone().requires_grad_(True) for p in params]
    opt = Adam(params, lr=lr)
    sign = -1.0 if objective == "id_ls" else 1.0
    attacker = None if objective == "id_ls" else objective.split("_")[1]
    best_val, best_params, hist, scale = None, None, [], None
    t_start = time.time()
    for step in range(steps + 1):
        out = problem.metrics(build(params), attacker=attacker, identifier=identifier)
        cons = out["constraints"]
        val = out["id_ls"] if objective == "id_ls" else out["damage"].value
        if scale is None:
            scale = val.detach().abs().mean().clamp_min(1e-12)
        feas = cons.feasible.detach()
        v = val.detach()
        hist.append(dict(step=step, objective=v.tolist(), energy_ratio=cons.energy_ratio.detach().tolist(),
                         cond_ratio=cons.cond_ratio.detach().tolist(), feasible=feas.tolist(),
                         seconds=time.time() - t_start))
        score = -sign * v
        for i in range(v.shape[0]):
            if bool(feas[i]) and (best_val is None or float(score[i]) > best_val):
                best_val, best_params = float(score[i]), _pick(params, i)
        if log:
            log(f"  [{objective}] step {step:3d}  obj {[round(float(z), 5) for z in v]}  "
                f"E/E0 {[round(float(z), 3) for z in cons.energy_ratio.detach()]}  ({time.time() - t_start:.0f} s)")
        if step == steps:
            break
        loss = (sign * val / scale + cons.penalty).sum()
        opt.zero_grad()
        loss.backward()
        if all(bool(torch.isfinite(p.grad).all()) for p in params):
            opt.step()
        elif log:
            log(f"  [{objective}] step {step}: non-finite gradient, step skipped")
    if best_params is None:
        raise InfeasibleDesignError(f"optimize({objective}): no feasible iterate in {steps} steps; loosen the "
                                    f"constraints (energy_factor {problem.energy_factor}, cond_factor "
                                    f"{problem.cond_factor}) or lower lr ({lr})")
    return OptimResult(best_params=best_params, best_value=-sign * best_val, history=hist,
                       seconds=time.time() - t_start)
