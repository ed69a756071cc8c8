"""Camouflage designed by gradient (docs/theory.md, section 9).

* :mod:`~arrl_torch.design.problem`: :class:`DesignProblem` (exploration, attacker models, objectives) and
  its :class:`Constraints` (exploration energy, learner conditioning, penalty, feasibility).
* :mod:`~arrl_torch.design.optimizer`: :func:`optimize`, Adam on a family's parameters for one objective.
* :mod:`~arrl_torch.design.game`: :func:`play_game`, the designer against a learning attacker.
* :mod:`~arrl_torch.design.assess`: :func:`assess_design`, the reported numbers of one design.
* :mod:`~arrl_torch.design.certified`: :func:`certified_damage`, the certified worst case over the defender's
  secret draw (:class:`SecretCamouflage`; the model-free bound :func:`model_free_bound`, and the class best
  response), and :func:`learned_damage`, the learned attackers against it.
* :mod:`~arrl_torch.design.stackelberg`: :func:`play_stackelberg`, the designer's secret against the class
  best response, with the exploitability gap per round.
* :mod:`~arrl_torch.design.nonlinear`: :func:`assess_nonlinear`, designs made on a linearisation run on the
  nonlinear plant (antithetic-pair learning and eavesdropping, the attack on the plant, the ISS check).

The families of ``F(t)`` live in :mod:`arrl_torch.signals` and are re-exported here. The case studies'
problems are built next to their plants: :func:`arrl_torch.systems.consensus.consensus_design_problem`,
:func:`arrl_torch.systems.kundur.kundur_design_problem`.
"""
from ..signals import (SCHATTEN_LOG2, SMOOTH_MAX_P, ConstantCamouflage, FourierCamouflage, MLPCamouflage,
                       NormalizedCamouflage, PiecewiseLinearCamouflage, mlp_init, schatten_norm, smooth_max)
from .assess import assess_design
from .certified import (CertifiedDamage, ModelFreeBound, SecretCamouflage, certified_damage, learned_damage,
                        model_free_bound, sign_secret)
from .game import GameResult, play_game
from .optimizer import OptimResult, optimize
from .problem import Constraints, DesignProblem, exploration_grid
from .stackelberg import StackelbergResult, play_stackelberg, secret_builder

__all__ = ["exploration_grid", "schatten_norm", "smooth_max", "NormalizedCamouflage", "ConstantCamouflage",
           "FourierCamouflage", "PiecewiseLinearCamouflage", "MLPCamouflage", "mlp_init", "DesignProblem",
           "Constraints", "optimize", "OptimResult", "play_game", "GameResult", "assess_design", "SCHATTEN_LOG2",
           "SMOOTH_MAX_P", "SecretCamouflage", "CertifiedDamage", "certified_damage", "learned_damage", "sign_secret",
           "ModelFreeBound", "model_free_bound",
           "play_stackelberg", "StackelbergResult", "secret_builder"]

# The designs on a nonlinear plant (docs/theory.md, section 12): :func:`assess_nonlinear`.
from .nonlinear import antithetic_data, assess_nonlinear  # noqa: E402

__all__ += ["assess_nonlinear", "antithetic_data"]
