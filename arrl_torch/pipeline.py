"""The whole case study of the attacker as one pipeline: explore -> learn -> eavesdrop -> feedback and covert attack.

:func:`run_timeline` composes the parts, each from its own module: the exploration (probe, optional
camouflage; :func:`~arrl_torch.simulate.simulate`), the learning (:func:`~arrl_torch.learn.learn`), the
eavesdropper's identification from the recorded exploration (:mod:`arrl_torch.identify`), and the
feedback ``u = -K xbar`` with probe and camouflage removed, attacked from ``attack.start`` until
``T_end`` (:func:`~arrl_torch.attacks.simulate_covert_attack`). Every step is a torch operation, so the
metrics of the :class:`Timeline` are differentiable with respect to the probe, the camouflage and the
attack parameters.

Each phase takes one small option object: :class:`ExploreOptions`, :class:`LearnOptions`,
:class:`EavesdropOptions` and :class:`AttackOptions`.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, fields
from typing import Any, Callable, Optional, Union

import torch

from ._checks import check_plant
from .attacks import GRID_RTOL, CovertAttackRun, simulate_covert_attack
from .data import IntervalData, interval_data
from .errors import AttackConfigError, ParameterError
from .identify import IdentifiedModel, identify_ls, worst_case_model
from .learn import LearnResult, learn
from .signals.attack import AttackSignal, FourierAttack
from .simulate import Trajectory, simulate
from ._checks import broadcast_shapes

__all__ = ["ATTACKER_MODELS", "ExploreOptions", "LearnOptions", "EavesdropOptions", "AttackOptions", "Timeline",
           "run_timeline"]

ATTACKER_MODELS = ("ls", "worst_case", "exact")


@dataclass(frozen=True, eq=False)
class ExploreOptions:
    """The exploration ``0 .. t_start``, ``t_start = n_samples * dt``.

    probe : callable ``u0(t) -> (*batch, m)``, the exploration signal
    camouflage : callable ``F(t) -> (*batch, m, n)`` or None (nominal design)
    dt, n_samples, substeps : sample period, number of samples, RK4 steps per sample
    gamma : float or None, ISS bound checked on the camouflage at every stage time
    """

    probe: Callable
    camouflage: Optional[Callable] = None
    dt: float = 0.01
    n_samples: int = 200
    substeps: int = 40
    gamma: Optional[float] = None

    @property
    def t_start(self) -> float:
        """End of the exploration (start of the feedback phase), seconds."""
        return self.n_samples * self.dt


@dataclass(frozen=True, eq=False)
class LearnOptions:
    """The learning (:func:`arrl_torch.learn`): weights, initial stabilising gain, algorithm, stopping rule.

    algorithm : ``"alg1"``, ``"alg2"`` or ``"reduced"``; the learned ``K`` is applied after exploration
    """

    Q: Any
    R: Any
    K0: Any
    algorithm: str = "alg1"
    tol: float = 1e-12
    max_iter: int = 50


@dataclass(frozen=True, eq=False)
class EavesdropOptions:
    """The attacker's model.

    model : ``"ls"`` (eavesdropper least squares, :func:`~arrl_torch.identify.identify_ls`), ``"worst_case"``
        (:func:`~arrl_torch.identify.worst_case_model` with ``eps_sc``), ``"exact"`` (``A~ = A, B~ = B``), or
        an IdentifiedModel to use as it is; the last two and ``"worst_case"`` need ``system.A``, ``.B``
    eps_sc : float, the paper's scaling factor of the worst case
    """

    model: Union[str, IdentifiedModel] = "ls"
    eps_sc: float = 2.0

    def __post_init__(self):
        if not isinstance(self.model, IdentifiedModel) and self.model not in ATTACKER_MODELS:
            raise AttackConfigError(f"attacker: expected one of {ATTACKER_MODELS} or an IdentifiedModel, got "
                                    f"{self.model!r}")


@dataclass(frozen=True, eq=False)
class AttackOptions:
    """The feedback phase ``t_start .. T_end`` and its covert attack.

    signal : AttackSignal, FourierAttack or None (no attack); it starts at ``signal.start >= t_start``
    T_end : float, end of the simulation in seconds
    substeps : int, RK4 steps per sample after exploration
    """

    signal: Optional[Union[AttackSignal, FourierAttack]] = None
    T_end: float = 10.0
    substeps: int = 2


@dataclass
class Timeline:
    """The whole case study (docs/theory.md, section 6) for one design.

    Attributes
    ----------
    exploration : Trajectory, ``0 .. t_start``
    data : IntervalData of the exploration (with the camouflage record if any)
    learned : LearnResult
    attacker : IdentifiedModel, the attacker's ``(A~, B~)``
    closed_loop : CovertAttackRun, ``t_start .. T_end``
    """

    exploration: Trajectory
    data: IntervalData
    learned: LearnResult
    attacker: IdentifiedModel
    closed_loop: CovertAttackRun

    @property
    def t(self) -> torch.Tensor:
        """(S + T,) all sample times, exploration then feedback (the shared sample at ``t_start`` once)."""
        return torch.cat([self.exploration.t, self.closed_loop.t[1:]])

    def _join(self, expl: torch.Tensor, cl: torch.Tensor) -> torch.Tensor:
        b = broadcast_shapes(expl.shape[:-2], cl.shape[:-2])
        return torch.cat([expl.expand(*b, *expl.shape[-2:]), cl[..., 1:, :].expand(*b, cl.shape[-2] - 1,
                                                                                     cl.shape[-1])], -2)

    @property
    def x(self) -> torch.Tensor:
        """(*batch, S + T, n) actual states over the whole timeline."""
        return self._join(self.exploration.x, self.closed_loop.x)

    @property
    def xbar(self) -> torch.Tensor:
        """(*batch, S + T, n) measured states (equal to ``x`` before the attack)."""
        return self._join(self.exploration.x, self.closed_loop.xbar)

    @property
    def x_attack_free(self) -> torch.Tensor:
        """(*batch, S + T, n) the timeline without attack."""
        return self._join(self.exploration.x, self.closed_loop.x_attack_free)


# The keywords run_timeline took before the option objects: option class, {old keyword: field}.
_LEGACY_KEYWORDS = {
    "exploration": (ExploreOptions, {f.name: f.name for f in fields(ExploreOptions)}),
    "learning": (LearnOptions, {f.name: f.name for f in fields(LearnOptions)}),
    "eavesdropping": (EavesdropOptions, {"attacker": "model", "eps_sc": "eps_sc"}),
    "attack": (AttackOptions, {"T_end": "T_end", "feedback_substeps": "substeps"}),
}


def _check_legacy(legacy: dict) -> None:
    """Refuse unknown keywords; warn once about the deprecated loose keywords."""
    known = {old for _, names in _LEGACY_KEYWORDS.values() for old in names}
    unknown = sorted(set(legacy) - known)
    if unknown:
        raise TypeError(f"run_timeline() got unexpected keyword arguments {unknown}")
    if legacy:
        warnings.warn(f"run_timeline: the keywords {sorted(legacy)} are deprecated; pass "
                      f"exploration=ExploreOptions(...), learning=LearnOptions(...), "
                      f"eavesdropping=EavesdropOptions(...) and attack=AttackOptions(...) (arrl_torch.pipeline)",
                      DeprecationWarning, stacklevel=3)


def _option(group: str, option, legacy: dict):
    """The option object of one phase: as given, or built from the deprecated keywords (or the defaults)."""
    cls, names = _LEGACY_KEYWORDS[group]
    kws = {field: legacy[old] for old, field in names.items() if old in legacy}
    if group == "attack" and not isinstance(option, AttackOptions):
        kws["signal"], option = option, None                # a bare attack signal, or None
    if option is None:
        if group in ("exploration", "learning") and not kws:
            raise TypeError(f"run_timeline() missing the argument {group}: expected {cls.__name__}")
        return cls(**kws)
    if kws:
        raise ParameterError(f"{group}: given as {cls.__name__} and as the keywords {sorted(kws)}; use one")
    if not isinstance(option, cls):
        raise TypeError(f"{group}: expected {cls.__name__}, got {type(option).__name__}")
    return option


def _eavesdrop(options: EavesdropOptions, system, data: IntervalData, camouflage) -> IdentifiedModel:
    """The attacker's model after the exploration."""
    if isinstance(options.model, IdentifiedModel):
        return options.model
    if options.model == "ls":
        return identify_ls(data, input="recorded")
    return worst_case_model(system.A, system.B, camouflage if options.model == "worst_case" else None,
                            eps_sc=options.eps_sc)


def run_timeline(system, x0, exploration: Optional[ExploreOptions] = None, learning: Optional[LearnOptions] = None,
                 *, attack: Union[AttackOptions, AttackSignal, FourierAttack, None] = None,
                 eavesdropping: Optional[EavesdropOptions] = None, **legacy) -> Timeline:
    """Exploration -> learning -> eavesdropper identification -> feedback -> covert attack -> ``T_end``.

    Parameters
    ----------
    system : LinearSystem or any plant (:func:`~arrl_torch._checks.check_plant`)
    x0 : (*batch, n) tensor, initial state
    exploration : ExploreOptions
    learning : LearnOptions
    attack : AttackOptions, or an attack signal (then ``AttackOptions(signal=attack)``), or None (no attack)
    eavesdropping : EavesdropOptions, default the least-squares eavesdropper
    **legacy : the loose keywords of earlier versions (``Q, R, K0, probe, camouflage, algorithm, attacker,
        eps_sc, dt, n_samples, substeps, feedback_substeps, T_end, gamma, tol, max_iter``), deprecated: they
        build the option objects and warn

    Returns
    -------
    Timeline

    Raises
    ------
    AttackConfigError
        Unknown attacker model, the attack starts before the exploration ends, times off the grid.
    """
    _check_legacy(legacy)
    ex = _option("exploration", exploration, legacy)
    lo = _option("learning", learning, legacy)
    ea = _option("eavesdropping", eavesdropping, legacy)
    at = _option("attack", attack, legacy)
    # Everything that can be checked fails before the (expensive) exploration.
    check_plant(system)
    if ea.model in ("worst_case", "exact") and not all(isinstance(getattr(system, a, None), torch.Tensor)
                                                        for a in ("A", "B")):
        raise AttackConfigError(f"attacker {ea.model!r}: needs a plant with matrices A and B, got "
                                f"{type(system).__name__}")
    t_start = ex.t_start
    if at.signal is not None and at.signal.start < t_start - GRID_RTOL * ex.dt:
        raise AttackConfigError(f"attack.start = {at.signal.start} s is before the end of exploration "
                                f"{t_start} s ({ex.n_samples} samples at {ex.dt} s)")
    traj = simulate(system, x0, dt=ex.dt, n_samples=ex.n_samples, substeps=ex.substeps, probe=ex.probe,
                    camouflage=ex.camouflage, gamma=ex.gamma)
    data = interval_data(traj)
    learned = learn(data, lo.Q, lo.R, lo.K0, algorithm=lo.algorithm, tol=lo.tol, max_iter=lo.max_iter)
    model = _eavesdrop(ea, system, data, ex.camouflage)
    cl = simulate_covert_attack(system, traj.x[..., -1, :], learned.K, model.A, model.B, at.signal, t_start=t_start,
                                T_end=at.T_end, dt=ex.dt, substeps=at.substeps)
    return Timeline(traj, data, learned, model, cl)
