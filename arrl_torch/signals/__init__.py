"""Signals: exploration probes, camouflage couplings (the paper's and every design family) and attack inputs."""
from .attack import ATTACK_KINDS, AttackSignal, FourierAttack, attack_basis
from .camouflage import (SCHATTEN_LOG2, SMOOTH_MAX_P, Camouflage, ConstantCamouflage, FourierCamouflage,
                         FunctionCamouflage, MLPCamouflage, NormalizedCamouflage, PiecewiseLinearCamouflage,
                         ScalarCamouflage, _paper_f, mlp_init, paper_camouflage, paper_f, paper_gamma, schatten_norm,
                         smooth_max)
from .grid import camouflage_sup_norm, check_iss, on_grid
from .probes import SumOfSines

__all__ = ["SumOfSines", "Camouflage", "ScalarCamouflage", "FunctionCamouflage", "paper_f", "paper_camouflage",
           "paper_gamma", "camouflage_sup_norm", "check_iss", "schatten_norm", "smooth_max", "NormalizedCamouflage",
           "ConstantCamouflage", "FourierCamouflage", "PiecewiseLinearCamouflage", "MLPCamouflage", "mlp_init",
           "SCHATTEN_LOG2", "SMOOTH_MAX_P", "AttackSignal", "FourierAttack", "attack_basis", "ATTACK_KINDS"]
