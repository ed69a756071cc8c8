"""The camouflage design problem: exploration, constraints and the attacker's objectives (docs/theory.md, section 9).

Objectives (differentiable: simulate -> interval data -> eavesdropper fit -> metric)
-----------------------------------------------------------------------------------
(a) ``id_ls``: the LS eavesdropper's ``||A~ - A||_F / ||A||_F`` (:func:`~arrl_torch.identify.identify_ls`).
(b) ``damage``: the covert damage (:func:`~arrl_torch.attacks.covert_damage`): with the attacker's model
    ``(A~, B~)`` and the Fourier attack class of the attack window (``m (2K+1)`` coefficients ``c``,
    unit energy ``int ||zeta||^2 = ||c||^2 = 1``),

        d(eps) = max { int_{T_a}^{T_end} x_att' Q x_att :  ||c|| = 1,  int_{T_a}^{T_end} ||r||^2 <= eps },

    ``x_att`` the attack-induced part of the true state, ``r = xbar - xbar_attack_free`` the residual the
    detector sees. Both integrals are quadratic forms ``c'H_D c``, ``c'H_r c``; the problem is solved
    exactly through its (tight) Lagrangian dual. Without camouflage ``A~ = A`` and ``H_r = 0``: the value is
    ``lambda_max(H_D)``, the best unconstrained attack (Lemma 1).

Constraints (:class:`Constraints`, quadratic penalty)
-----------------------------------------------------
* ISS bound: by construction of the families (:mod:`arrl_torch.signals`), normalised on
  :func:`exploration_grid`.
* Exploration energy: ``int ||x||^2 <= energy_factor * (energy without camouflage)``;
  penalty ``rho relu(E / E_none - energy_factor)^2``.
* Learner exact: the reduced ARRL data matrix ``[Ixx, Ixu + Ixpsi]`` keeps full rank and
  ``cond <= cond_factor * cond_none``; penalty ``rho relu(log(cond / (cond_factor cond_none)))^2``.
  A design is feasible only if both constraints hold.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

import torch

from ..attacks import AttackGramians, CovertDamage, attack_gramians, covert_damage
from ..identify import AwareIdentifier, IdentifiedModel, identify_ls
from ..simulate import simulate, stage_times
from ..data import IntervalData, interval_data
from ..errors import ParameterError
from ..linalg import lqr, sym_pairs, sym_weights
from ..metrics import attacker_id_error
from ..signals import paper_gamma

__all__ = ["exploration_grid", "Constraints", "DesignProblem", "ATTACKERS"]

# The attackers whose model the covert damage is computed against: the LS eavesdropper, the aware identifier.
ATTACKERS = ("ls", "aware")


def exploration_grid(t0: float, dt: float, n_samples: int, substeps: int, dtype=torch.float64,
                     device=None) -> torch.Tensor:
    """All RK4 stage times of an exploration, ``(2 S substeps + 1,)``: :func:`arrl_torch.simulate.stage_times`.

    The families are normalised on this grid, so ``sup ||F(t)||_2 <= gamma`` holds at every time the plant
    sees ``F``."""
    return stage_times(t0, dt, n_samples, substeps, dtype=dtype, device=device)


def _exploration_energy(data: IntervalData) -> torch.Tensor:
    """``int ||x||^2`` over the exploration: the sum of the diagonal entries of ``Ixx``, ``(*b,)``."""
    a, b = sym_pairs(data.n, device=data.Ixx.device)
    return data.Ixx[..., torch.nonzero(a == b).squeeze(-1)].sum((-1, -2))


def _reduced_cond(data: IntervalData) -> torch.Tensor:
    """Condition number of the reduced ARRL data matrix ``[Ixx w, Ixu + Ixpsi]`` (as in rank_report), ``(*b,)``."""
    w = sym_weights(data.n, dtype=data.Ixx.dtype, device=data.Ixx.device)
    U = data.Ixu if data.Ixpsi is None else data.Ixu + data.Ixpsi
    s = torch.linalg.svdvals(torch.cat([data.Ixx * w, U.flatten(-2)], -1))
    return s[..., 0] / s[..., -1]


@dataclass
class Constraints:
    """The exploration constraints of one design, each ``(*b,)`` (see the module docstring).

    energy : ``int ||x||^2``; energy_ratio : ``energy / energy_none``; cond : condition number of the reduced
    ARRL data matrix; cond_ratio : ``cond / cond_none``; penalty : the differentiable quadratic penalty of
    both constraints (weight ``rho``); feasible : bool, both constraints hold.
    """

    energy: torch.Tensor
    energy_ratio: torch.Tensor
    cond: torch.Tensor
    cond_ratio: torch.Tensor
    penalty: torch.Tensor
    feasible: torch.Tensor

    def as_dict(self) -> dict:
        return dict(energy=self.energy, energy_ratio=self.energy_ratio, cond=self.cond, cond_ratio=self.cond_ratio,
                    penalty=self.penalty, feasible=self.feasible)


@dataclass
class DesignProblem:
    """Everything fixed while the camouflage is designed (exploration, weights, attack set-up, constraints).

    The case studies build theirs: :func:`arrl_torch.systems.consensus.consensus_design_problem`,
    :func:`arrl_torch.systems.kundur.kundur_design_problem` (the former ``DesignProblem.consensus`` is a
    deprecated alias attached by :mod:`arrl_torch.systems.consensus`, since design imports no case study).

    Attributes
    ----------
    system : plant with ``A, B`` (``LinearSystem``); x0 : (n,); probe : exploration signal ``u0``
    Q, R, K0 : learner weights and initial gain; dt, n_samples : exploration sampling; t0 : start
    substeps : RK4 steps per sample inside the optimisation loops (``substeps_eval`` for reported numbers)
    gamma : ISS bound; eps : residual-energy threshold of the detector (also the covert budget)
    T_window : attack window length ``T_end - T_a``; T_attack : ``T_a`` (absolute, for reporting)
    n_harmonics : attack class size (``m (2K+1)`` coefficients); attack_dt / attack_dt_eval : RK4 step
    energy_factor, cond_factor : constraint levels relative to the exploration without camouflage
    rho : penalty weight; n_legendre, n_sines : the aware identifier's basis
    K_explore : (m, n) optional feedback during exploration (recorded ``u = u0 - K_explore x``; the
        eavesdropper sees this ``u``)
    energy_none, cond_none : (set on construction) the exploration without camouflage
    K_model : (set on construction) the model-based LQR gain
    """

    system: object
    x0: torch.Tensor
    probe: Callable
    Q: torch.Tensor
    R: torch.Tensor
    K0: torch.Tensor
    dt: float = 0.01
    n_samples: int = 200
    t0: float = 0.0
    substeps: int = 5
    substeps_eval: int = 10
    gamma: float = field(default_factory=paper_gamma)
    eps: float = 1e-3
    T_window: float = 5.0
    T_attack: float = 5.0
    n_harmonics: int = 3
    attack_dt: float = 0.02
    attack_dt_eval: float = 0.01
    energy_factor: float = 2.0
    cond_factor: float = 10.0
    rho: float = 100.0
    n_legendre: int = 0
    n_sines: int = 12
    K_explore: Optional[torch.Tensor] = None
    name: str = "plant"

    def __post_init__(self):
        self.A, self.B = self.system.A, self.system.B
        self.n, self.m = self.system.n, self.system.m
        self.K_model = lqr(self.A, self.B, self.Q, self.R).K
        with torch.no_grad():
            _, _, data = self.explore(None)
        self.energy_none = float(_exploration_energy(data))
        self.cond_none = float(_reduced_cond(data))

    @property
    def T_explore(self) -> float:
        return self.dt * self.n_samples

    def t_grid(self, substeps: Optional[int] = None) -> torch.Tensor:
        """The exploration's RK4 stage times (:func:`exploration_grid`), ``(T,)``."""
        return exploration_grid(self.t0, self.dt, self.n_samples, substeps or self.substeps, dtype=self.A.dtype,
                                device=self.A.device)

    def explore(self, cam, substeps: Optional[int] = None):
        """Run the exploration; returns ``(trajectory, stage record, interval data)``."""
        traj = simulate(self.system, self.x0, dt=self.dt, n_samples=self.n_samples,
                        substeps=substeps or self.substeps, probe=self.probe, camouflage=cam,
                        t0=self.t0, K=self.K_explore, record_stages=True)
        return traj, traj.stages, interval_data(traj)

    def identifier(self) -> AwareIdentifier:
        """A fresh camouflage-aware identifier with this problem's basis."""
        return AwareIdentifier(self.t0, self.T_explore, n_legendre=self.n_legendre, n_sines=self.n_sines)

    def constraints(self, data: IntervalData) -> Constraints:
        """The constraints of one exploration's interval data (differentiable)."""
        E = _exploration_energy(data)
        cond = _reduced_cond(data)
        er, cr = E / self.energy_none, cond / self.cond_none
        penalty = self.rho * (torch.relu(er - self.energy_factor) ** 2
                              + torch.relu(torch.log(cr / self.cond_factor)) ** 2)
        feasible = (er <= self.energy_factor) & (cr <= self.cond_factor)
        return Constraints(energy=E, energy_ratio=er, cond=cond, cond_ratio=cr, penalty=penalty, feasible=feasible)

    def damage(self, model: IdentifiedModel, *, K: Optional[torch.Tensor] = None,
               attack_dt: Optional[float] = None) -> tuple[AttackGramians, CovertDamage]:
        """The attack-window Gramians of an attacker's model ``(A~, B~)`` and the exact covert damage ``d(eps)``.

        ``K`` : the learner's gain in the attack window (default the model-based LQR gain ``K_model``);
        ``attack_dt`` : the window's RK4 step (default ``attack_dt``).
        """
        G = attack_gramians(self.A, self.B, self.K_model if K is None else K, model.A, model.B, self.Q,
                            T_window=self.T_window, n_harmonics=self.n_harmonics,
                            dt=self.attack_dt if attack_dt is None else attack_dt)
        return G, covert_damage(G.H_D, G.H_r, self.eps)

    def metrics(self, cam, *, attacker: Optional[str] = None, identifier: Optional[AwareIdentifier] = None,
                substeps: Optional[int] = None, attack_dt: Optional[float] = None, K=None,
                explored: Optional[tuple] = None) -> dict:
        """Differentiable objectives and constraints of one exploration.

        Returns a dict with ``traj``, ``record``, ``data``; ``constraints`` (:class:`Constraints`) and its
        fields ``energy``, ``energy_ratio``, ``cond``, ``cond_ratio``, ``penalty``, ``feasible`` (all ``(*b,)``);
        ``id_ls``, ``model_ls`` and, with ``identifier``, ``id_aware``, ``model_aware``; with ``attacker`` in
        :data:`ATTACKERS` also ``gramians`` and ``damage`` (a :class:`~arrl_torch.attacks.CovertDamage`
        against that attacker's model, see :meth:`damage`). ``explored``: ``explore(cam, substeps)``'s result
        when the caller has it already (``cam`` is then not explored again).
        """
        if attacker is not None and attacker not in ATTACKERS:
            raise ParameterError(f"attacker: expected None or one of {ATTACKERS}, got {attacker!r}")
        if attacker == "aware" and identifier is None:
            raise ParameterError("attacker='aware' needs identifier (an AwareIdentifier), got None")
        traj, rec, data = self.explore(cam, substeps) if explored is None else explored
        cons = self.constraints(data)
        out = dict(traj=traj, record=rec, data=data, constraints=cons, **cons.as_dict())
        eav = data.without_camouflage_record()
        out["model_ls"] = identify_ls(eav)
        out["id_ls"] = attacker_id_error(out["model_ls"].A, self.A)
        if identifier is not None:
            out["model_aware"] = identifier.fit(eav, rec)
            out["id_aware"] = attacker_id_error(out["model_aware"].A, self.A)
        if attacker is not None:
            out["gramians"], out["damage"] = self.damage(out[f"model_{attacker}"], K=K, attack_dt=attack_dt)
        return out
