"""Multi-machine power grid of flux-decay machines and static exciters, for any PST-style case.

Model (Sauer & Pai, *Power System Dynamics and Stability*, one-axis / flux-decay model), per
machine ``i`` on the 100 MVA system base::

    delta_i'  = omega_i                                             (omega: rad/s deviation from 2*pi*f)
    omega_i'  = ws / (2 H_i) * (Pm_i - Pe_i - D_i * omega_i / ws)
    Eq_i'     = (-Eq_i - (Xd_i - Xd'_i) Id_i + Efd_i) / Td0'_i
    Efd_i'    = (-Efd_i + KA_i (Vref_i + v_i - Vt_i)) / TA_i        (machines with an exciter)
    Pe_i      = Eq_i Iq_i + (Xq_i - Xd'_i) Id_i Iq_i
    stator    Vd = -Ra Id + Xq Iq,  Vq = Eq - Ra Iq - Xd' Id,  injection (Id + j Iq) e^{j(delta - pi/2)}

A machine without an exciter in the case keeps its field voltage at the operating-point value (no
``Efd`` state, no input). With ``N`` machines and ``E`` exciters the state vector (flat, length
``3N + E``) is ``[delta_1..N (rad), omega_1..N (rad/s), Eq'_1..N (pu), Efd of the E exciter machines (pu)]``
and the input ``v`` (length ``E``, pu) is added to each AVR reference. ``Pm`` is the air-gap power at
the operating point (no governors).

Network: loads are constant impedances ``(P_L - j Q_L) / |V|^2`` at their power-flow voltage;
generation at a bus without a machine becomes a constant negative-load admittance
``-(P_G - j Q_G) / |V|^2`` (as PST does). The network, with each machine's ``Ra + j Xd'`` added between
its terminal and an internal node, is Kron-reduced to the ``N`` internal nodes: ``I = Y_red E'``, where
``E' = V + (Ra + j Xd') I``. Saliency is handled exactly: in machine ``i``'s dq frame
``E'_i = (Xq - Xd') Iq_i + j Eq_i``, so the d-component is an algebraic function of the current; the
resulting ``N x N`` real linear equation for ``Iq`` is solved in every call (``saliency="exact"``).
``saliency="xq_eq_xd"`` sets ``Xq := Xd'`` (round-rotor approximation; no solve). docs/theory.md,
section 12.

Everything in :meth:`FluxDecayGrid.f` is torch: batched over leading dimensions and differentiable;
:meth:`FluxDecayGrid.linearize` is the autograd Jacobian. The power flow and the reduction are numpy
(they run once).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Mapping, Optional, Union

import numpy as np
import torch

from ..errors import CaseDataError, ParameterError, ShapeError
from .._checks import check_scalar
from .powerflow import PowerFlowResult, load_case, machine_params_system_base, power_flow
from .._checks import broadcast_shapes

__all__ = ["FluxDecayGrid", "ReducedGridPlant", "ReducedLinearModel", "state_names"]

# Complex eigenvalues below this frequency are not counted as oscillatory modes.
MIN_OSC_FREQ_HZ = 0.05
# A mode is electromechanical when angles and speeds hold at least this share of its participation.
ELECTROMECHANICAL_SHARE = 0.3
# |Im(lambda)| below this (relative to the spectral radius) counts as a real eigenvalue.
REAL_EIG_RTOL = 1e-6
# A local mode is assigned to an area holding this many times the other area's intra-area energy.
LOCAL_AREA_RATIO = 2.0
# A machine participates in a mode when its speed participation is at least this fraction of the
# largest machine's (the machines listed in a mode's "machines").
MACHINE_PARTICIPATION_SHARE = 0.1
# Without areas in the case, a mode is inter-area when at least this many machines swing in it: the
# effective number (sum p)^2 / sum p^2 of the machines' speed participations p (1 when one machine holds
# all of it, N when all hold the same). The NE39 case's local modes measure 1.5-2.2, its slower group
# modes 3.3-4.7 (open loop).
INTER_AREA_MIN_MACHINES = 3.0


def state_names(n_machines: int, exciter_machines: List[int]) -> List[str]:
    """``delta1..N, omega1..N, Eq1..N`` and ``Efd<i>`` for each exciter machine (1-based numbers)."""
    r = range(1, n_machines + 1)
    return ([f"delta{i}" for i in r] + [f"omega{i}" for i in r] + [f"Eq{i}" for i in r]
            + [f"Efd{i + 1}" for i in exciter_machines])


@dataclass
class ReducedLinearModel:
    """Linearised grid in relative-angle coordinates ``z = T (x - x_eq)``.

    Attributes
    ----------
    A : (n_red, n_red) tensor
    B : (n_red, m) tensor
    T : (n_red, n) tensor
        ``z = T dx``; rows: ``delta_i - delta_ref`` (i != ref), then omega, Eq, Efd.
    T_right : (n, n_red) tensor
        Right inverse (``T T_right = I``) with ``delta_ref = 0``: ``dx = T_right z`` up to a
        common angle shift, which does not affect the dynamics.
    state_names : list of str
    ref : int
        Reference machine (0-based).
    """

    A: torch.Tensor
    B: torch.Tensor
    T: torch.Tensor
    T_right: torch.Tensor
    state_names: List[str]
    ref: int


class FluxDecayGrid:
    """Flux-decay multi-machine grid built from a case (see the module docstring for the model).

    Parameters
    ----------
    case : str or dict
        A case name of :data:`~arrl_torch.systems.powerflow.CASE_FILES` (``"d2asbeg"``, ``"ex12_6"``,
        ``"ne39"``) or a case dict (see :func:`~arrl_torch.systems.powerflow.load_case`).
    saliency : {"exact", "xq_eq_xd"}
        Exact dq treatment of ``Xq != Xd'`` or the ``Xq = Xd'`` approximation.
    damping : float, optional
        Override the machines' damping ``D`` (pu on the system base); default: the case's.
    pf_kwargs : dict, optional
        Passed to :func:`~arrl_torch.systems.powerflow.power_flow`, on top of the case's own
        ``"power_flow_options"`` (the NE39 case turns reactive limits off there).
    ref : int, optional
        Default reference machine (0-based) of the relative coordinates; default: the machine at the
        swing bus (the first machine if none is).
    dtype : torch.dtype
    device : torch.device or str, optional (default CPU): where every tensor of the model lives

    Attributes
    ----------
    n, m : int
        ``3 N + E`` states, ``E`` inputs (``N`` machines, ``E`` exciters).
    n_machines : int
    exciter_machines : list of int
        0-based machines with an exciter, in the order of the ``Efd`` states and the inputs.
    x_eq : (n,) tensor
        Equilibrium (absolute states) from the power flow; ``f(t, x_eq, 0) = 0``.
    pf : PowerFlowResult
    params : dict of tensors on the system base: ``H, D, xd, xd_t, xq, ra, Td0, Pm, Efd0`` of shape
        ``(N,)``; ``KA, TA, Vref`` of shape ``(E,)``
    Y_red : (N, N) complex ndarray
        Reduced admittance between the internal nodes.
    ws : float
        Synchronous speed ``2 pi f`` (rad/s).
    areas : list of int or None
        Each machine's area from the case (``None`` when the case gives none).
    state_names : list of str
    """

    # A subclass fixed to one grid size sets this (the machine count its API promises).
    _required_machines: Optional[int] = None

    def __init__(self, case: Union[str, Mapping], *, saliency: str = "exact", damping: Optional[float] = None,
                 pf_kwargs: Optional[dict] = None, ref: Optional[int] = None, dtype: torch.dtype = torch.float64, device=None):
        if saliency not in ("exact", "xq_eq_xd"):
            raise ParameterError(f"saliency: got {saliency!r}; expected 'exact' or 'xq_eq_xd'")
        if damping is not None:
            damping = check_scalar(damping, "damping", nonnegative=True)
        self.case = load_case(case)
        self.name = self.case.get("name", "custom")
        self.saliency = saliency
        self.dtype = dtype
        self.device = torch.device("cpu") if device is None else torch.device(device)
        macs = self.case["machines"]
        need = self._required_machines
        if need is not None and len(macs) != need:
            raise CaseDataError(f"case: {len(macs)} machines; {type(self).__name__} needs {need}")
        if not self.case["exciters"]:
            raise CaseDataError("case['exciters']: no exciter; the grid's inputs are the AVR references")
        self.n_machines = N = len(macs)
        exc_ids = {e["machine"] for e in self.case["exciters"]}
        self.exciter_machines = [k for k, mc in enumerate(macs) if mc["id"] in exc_ids]
        self.n = 3 * N + len(self.exciter_machines)
        self.m = len(self.exciter_machines)
        self.state_names = state_names(N, self.exciter_machines)
        kw = dict(self.case.get("power_flow_options", {}))
        kw.update(pf_kwargs or {})
        self.pf: PowerFlowResult = power_flow(self.case, **kw)
        self.ws = 2.0 * math.pi * float(self.case["frequency_hz"])
        if ref is None:
            slack = self.pf.bus_ids[self.pf.types.index("slack")]
            ref = next((k for k, mc in enumerate(macs) if mc["bus"] == slack), 0)
        self.ref = self._check_ref(ref)
        self._build(damping)

    @classmethod
    def from_case(cls, name: Union[str, Mapping], **kwargs) -> "FluxDecayGrid":
        """Build the grid from a named case (see the class parameters)."""
        return cls(name, **kwargs)

    def _default_area(self, k: int) -> Optional[int]:
        """Area of machine ``k`` when the case gives none."""
        return None

    def _check_ref(self, ref) -> int:
        if ref not in range(self.n_machines):
            raise ParameterError(f"ref: expected a machine index 0..{self.n_machines - 1}, got {ref!r}")
        return int(ref)

    # ------------------------------------------------------------------ construction
    def _build(self, damping):
        case, pf = self.case, self.pf
        N = self.n_machines
        base = float(case["base_mva"])
        macs = case["machines"]
        excs = {e["machine"]: e for e in case["exciters"]}
        p = [machine_params_system_base(mc, base) for mc in macs]
        get = lambda k: np.array([q[k] for q in p], float)
        ra, xd, xdt, xq, Td0, H, D = (get(k) for k in ("ra", "xd", "xd_t", "xq", "Td0_t", "H", "D"))
        if damping is not None:
            D = np.full(N, float(damping))
        if self.saliency == "xq_eq_xd":
            xq = xdt.copy()
        ex = self.exciter_machines
        KA = np.array([excs[macs[k]["id"]]["KA"] for k in ex], float)
        TA = np.array([excs[macs[k]["id"]]["TA"] for k in ex], float)
        areas = [mc.get("area", self._default_area(k)) for k, mc in enumerate(macs)]
        self.areas = None if any(a is None for a in areas) else [int(a) for a in areas]
        self.machine_buses = [mc["bus"] for mc in macs]

        # Network with loads (and machine-less generation) as constant admittances.
        Y = pf.Ybus.copy()
        V = pf.V
        nb = len(V)
        mac_idx = [pf.index(b) for b in self.machine_buses]
        for k, b in enumerate(case["buses"]):
            y_load = complex(b.get("p_load", 0.0), -b.get("q_load", 0.0)) / abs(V[k]) ** 2
            Y[k, k] += y_load
            if k not in mac_idx:
                Sg = complex(pf.p_gen[k], pf.q_gen[k])
                Y[k, k] -= np.conj(Sg) / abs(V[k]) ** 2
        y_int = 1.0 / (ra + 1j * xdt)
        Ynn = Y.copy()
        Yng = np.zeros((nb, N), complex)
        for i, k in enumerate(mac_idx):
            Ynn[k, k] += y_int[i]
            Yng[k, i] = -y_int[i]
        X = np.linalg.solve(Ynn, Yng)                 # bus voltages per unit internal voltage
        self.Y_red = np.diag(y_int) - Yng.T @ X        # Yng.T == Ygn (symmetric coupling)
        self._V_map = -X                               # V_bus = V_map @ E'

        # Operating point from the power flow (Sauer & Pai initialisation).
        Vt = V[mac_idx]
        S = pf.p_gen[mac_idx] + 1j * pf.q_gen[mac_idx]
        I = np.conj(S / Vt)                            # machine current (loads sit in Y)
        EQ = Vt + (ra + 1j * xq) * I
        delta = np.angle(EQ)
        rot = np.exp(-1j * (delta - np.pi / 2))
        Idq, Vdq = I * rot, Vt * rot
        Id, Iq, Vq = Idq.real, Idq.imag, Vdq.imag
        Eq = Vq + ra * Iq + xdt * Id
        Efd = Eq + (xd - xdt) * Id
        Pm = Eq * Iq + (xq - xdt) * Id * Iq
        Vref = np.abs(Vt[ex]) + Efd[ex] / KA

        t = lambda a: torch.as_tensor(np.asarray(a, float), dtype=self.dtype, device=self.device)
        self.params: Dict[str, torch.Tensor] = dict(
            H=t(H), D=t(D), xd=t(xd), xd_t=t(xdt), xq=t(xq), ra=t(ra), Td0=t(Td0), KA=t(KA), TA=t(TA),
            Pm=t(Pm), Vref=t(Vref), Efd0=t(Efd))
        self.G = t(self.Y_red.real)
        self.B_net = t(self.Y_red.imag)
        self.x_eq = t(np.concatenate([delta, np.zeros(N), Eq, Efd[ex]]))
        # Constants used in f, precomputed once.
        self._c = t(xq - xdt)
        self._k_omega = t(self.ws / (2.0 * H))
        self._d_over_ws = t(D / self.ws)
        self._xd_diff = t(xd - xdt)
        self._eye = torch.eye(N, dtype=self.dtype, device=self.device)
        self._exact = self.saliency == "exact"
        self._all_excited = len(ex) == N
        # Field voltage of all machines = constant part + exciter states mapped by S_exc.
        S_exc = np.zeros((len(ex), N))
        S_exc[np.arange(len(ex)), ex] = 1.0
        self._S_exc = t(S_exc)
        self._efd_const = t(np.where(S_exc.sum(0) > 0, 0.0, Efd))
        self._exc_index = torch.as_tensor(ex, dtype=torch.long, device=self.device)

    # ------------------------------------------------------------------ dynamics
    def _check(self, x, v):
        if not isinstance(x, torch.Tensor) or x.shape[-1:] != (self.n,):
            raise ShapeError(f"x: expected a tensor of shape (*batch, {self.n}), got "
                             f"{tuple(x.shape) if isinstance(x, torch.Tensor) else type(x)}")
        if v is not None and (not isinstance(v, torch.Tensor) or v.shape[-1:] != (self.m,)):
            raise ShapeError(f"v: expected a tensor of shape (*batch, {self.m}), got "
                             f"{tuple(v.shape) if isinstance(v, torch.Tensor) else type(v)}")

    def algebraic(self, x: torch.Tensor) -> Dict[str, torch.Tensor]:
        """Network/stator solution at state ``x``.

        Parameters
        ----------
        x : (*batch, n) tensor (absolute states)

        Returns
        -------
        dict of (*batch, N) tensors: ``Id, Iq`` (machine dq currents), ``Ed`` (d-axis voltage
        behind ``Xd'``, ``(Xq - Xd') Iq``), ``Vd, Vq, Vt`` (terminal voltage), ``Pe`` (air-gap power).
        """
        self._check(x, None)
        N = self.n_machines
        delta, Eq = x[..., 0:N], x[..., 2 * N:3 * N]
        diff = delta.unsqueeze(-2) - delta.unsqueeze(-1)        # [i, k] = delta_k - delta_i
        cos, sin = torch.cos(diff), torch.sin(diff)
        ReM = self.G * cos - self.B_net * sin                   # M = Y_red[i,k] e^{j(delta_k - delta_i)}
        ImM = self.G * sin + self.B_net * cos
        rhs = (ReM @ Eq.unsqueeze(-1)).squeeze(-1)
        if self._exact:
            # Iq = Im(M) diag(c) Iq + Re(M) Eq  with  Ed = c Iq, c = Xq - Xd'.
            Iq = torch.linalg.solve(self._eye - ImM * self._c, rhs)
            Ed = self._c * Iq
            Id = (ReM @ Ed.unsqueeze(-1) - ImM @ Eq.unsqueeze(-1)).squeeze(-1)
        else:
            Iq = rhs
            Ed = torch.zeros_like(Iq)
            Id = -(ImM @ Eq.unsqueeze(-1)).squeeze(-1)
        p = self.params
        Vd = Ed - p["ra"] * Id + p["xd_t"] * Iq
        Vq = Eq - p["ra"] * Iq - p["xd_t"] * Id
        Vt = torch.sqrt(Vd * Vd + Vq * Vq)
        Pe = Ed * Id + Eq * Iq
        return dict(Id=Id, Iq=Iq, Ed=Ed, Vd=Vd, Vq=Vq, Vt=Vt, Pe=Pe)

    def f(self, t, x: torch.Tensor, v: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Nonlinear right-hand side on ABSOLUTE states.

        Parameters
        ----------
        t : float or tensor
            Time (unused: the grid is autonomous).
        x : (*batch, n) tensor
            ``[delta (rad), omega (rad/s deviation), Eq' (pu)]`` of every machine, then ``Efd (pu)`` of
            the exciter machines.
        v : (*batch, m) tensor, optional
            Supplementary inputs added to the AVR references (pu); ``None`` means zero.

        Returns
        -------
        dxdt : (*batch, n) tensor (broadcast batch of ``x`` and ``v``)
        """
        alg = self.algebraic(x)
        if v is not None:
            self._check(x, v)
        p = self.params
        N = self.n_machines
        omega, Eq, Efd = x[..., N:2 * N], x[..., 2 * N:3 * N], x[..., 3 * N:]
        d_omega = self._k_omega * (p["Pm"] - alg["Pe"] - self._d_over_ws * omega)
        if self._all_excited:
            Efd_all, Vt = Efd, alg["Vt"]
        else:
            Efd_all = self._efd_const + Efd @ self._S_exc
            Vt = alg["Vt"][..., self._exc_index]
        d_Eq = (-Eq - self._xd_diff * alg["Id"] + Efd_all) / p["Td0"]
        u = p["Vref"] - Vt if v is None else p["Vref"] + v - Vt
        d_Efd = (-Efd + p["KA"] * u) / p["TA"]
        if v is not None and v.shape[:-1] != x.shape[:-1]:
            shape = broadcast_shapes(x.shape[:-1], v.shape[:-1]) + (N,)
            omega, d_omega, d_Eq = omega.expand(shape), d_omega.expand(shape), d_Eq.expand(shape)
        return torch.cat([omega, d_omega, d_Eq, d_Efd], dim=-1)

    def f_dev(self, t, dx: torch.Tensor, v: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Right-hand side on deviations ``dx = x - x_eq`` (same shapes as :meth:`f`)."""
        return self.f(t, self.x_eq.to(dx) + dx, v)

    # ------------------------------------------------------------------ linearisation
    def linearize(self, x: Optional[torch.Tensor] = None, v: Optional[torch.Tensor] = None):
        """Jacobians of ``f`` by reverse-mode autograd (the computation of ``torch.func.jacrev``, see
        :func:`_jacobian`).

        Parameters
        ----------
        x : (n,) tensor, optional (default ``x_eq``)
        v : (m,) tensor, optional (default 0)

        Returns
        -------
        A : (n, n) tensor
        B : (n, m) tensor
        """
        x = self.x_eq.clone() if x is None else x
        v = torch.zeros(self.m, dtype=x.dtype, device=x.device) if v is None else v
        return _jacobian(lambda xx, vv: self.f(0.0, xx, vv), x, v)

    def modes(self, A: Optional[torch.Tensor] = None, *, state_names: Optional[List[str]] = None
              ) -> List[dict]:
        """Modal analysis: one entry per real eigenvalue or complex pair (positive imaginary part).

        Parameters
        ----------
        A : (n_a, n_a) tensor, optional
            Default: the full ``A`` of :meth:`linearize`. A reduced ``A`` may be given with its
            ``state_names`` (the speed states must be named ``omega1..N``).

        Returns
        -------
        list of dict, sorted by frequency (descending) then real part: ``eigenvalue`` (re, im),
        ``freq_hz``, ``damping_ratio``, ``kind`` ('inter-area' | 'local' | 'other'), ``area``
        (the area of a local mode when one area dominates its intra-area motion, else None; only for
        cases with areas), ``participation`` (dict state -> normalised participation factor, sums to 1),
        ``dominant`` (the three largest), ``speed_shape`` (|.| and angle in degrees of the speed
        components normalised to the largest), ``machines`` (1-based machines whose speed
        participation is at least ``MACHINE_PARTICIPATION_SHARE`` of the largest, largest first; empty
        for modes of kind 'other') and ``groups`` (those machines split into the group swinging with the
        most participating machine and the group swinging against it, by the sign of the cosine of
        their speed-shape phase difference), ``effective_machines`` (``(sum p)^2 / sum p^2`` of the
        machines' speed participations ``p``: how many machines swing; None for 'other').

        Kind: with areas in the case, inter-area when the area centres of inertia swing against each
        other with more (inertia-weighted) energy than the machines within their areas, else local.
        Without areas, inter-area when at least ``INTER_AREA_MIN_MACHINES`` machines swing (effective
        number) in two opposing groups, else local (one machine, or a pair, swings).
        """
        if A is None:
            A, _ = self.linearize()
            state_names = self.state_names
        names = state_names or self.state_names
        N = self.n_machines
        An = A.detach().cpu().numpy().astype(float)
        if An.shape != (len(names), len(names)):
            raise ShapeError(f"A: shape {An.shape} does not match {len(names)} state names")
        lam, R = np.linalg.eig(An)
        L = np.linalg.inv(R)                               # rows: left eigenvectors, L R = I
        P = np.abs(R * L.T)                                # p[k, i] = |R[k, i] L[i, k]|
        P = P / P.sum(axis=0, keepdims=True)
        w_idx = [names.index(f"omega{i}") for i in range(1, N + 1)]
        em_idx = [k for k, s in enumerate(names) if s.startswith(("delta", "omega"))]
        M = self.params["H"].numpy() * 2.0 / self.ws
        out = []
        # Zero eigenvalues of the absolute angles form a Jordan block: rounding splits them into
        # a pair with imaginary parts ~ sqrt(eps); such pairs are real eigenvalues, not modes.
        real_tol = REAL_EIG_RTOL * max(1.0, float(np.max(np.abs(lam))))
        for i, l in enumerate(lam):
            if abs(l.imag) < real_tol:
                l = complex(l.real, 0.0)
            elif l.imag < 0:
                continue
            freq = l.imag / (2 * np.pi)
            zeta = -l.real / abs(l) if abs(l) > 0 else 1.0
            part = P[:, i]
            shape = R[w_idx, i]
            shape = shape / shape[np.argmax(np.abs(shape))]
            kind, area, machines, groups, n_eff = "other", None, [], [], None
            if freq >= MIN_OSC_FREQ_HZ and part[em_idx].sum() >= ELECTROMECHANICAL_SHARE:
                machines, groups = self._groups(part[w_idx], shape)
                p_w = part[w_idx]
                n_eff = float(p_w.sum() ** 2 / np.sum(p_w ** 2))
                if self.areas is not None and len(set(self.areas)) >= 2:
                    kind, area = self._classify(shape, M)
                else:
                    kind = "inter-area" if n_eff >= INTER_AREA_MIN_MACHINES and all(groups) else "local"
            order = np.argsort(part)[::-1]
            out.append(dict(
                eigenvalue=(float(l.real), float(l.imag)), freq_hz=float(freq), damping_ratio=float(zeta),
                kind=kind, area=area, participation={names[k]: float(part[k]) for k in range(len(names))},
                dominant=[names[k] for k in order[:3]],
                speed_shape=[(float(abs(s)), float(np.degrees(np.angle(s)))) for s in shape],
                machines=machines, groups=groups, effective_machines=n_eff))
        out.sort(key=lambda d: (-d["freq_hz"], d["eigenvalue"][0]))
        return out

    @staticmethod
    def _groups(p_speed, shape):
        """Participating machines (1-based, largest first) and the two opposing groups."""
        top = int(np.argmax(p_speed))
        sel = [int(k) for k in np.argsort(p_speed)[::-1] if p_speed[k] >= MACHINE_PARTICIPATION_SHARE * p_speed[top]]
        rel = np.real(shape[sel] * np.conj(shape[top]))
        g1 = [k + 1 for k, r in zip(sel, rel) if r >= 0]
        g2 = [k + 1 for k, r in zip(sel, rel) if r < 0]
        return [k + 1 for k in sel], [g1, g2]

    def _classify(self, shape, M):
        """('inter-area', None) if the area centres of inertia swing against each other with more
        (inertia-weighted) energy than the machines swing within their areas, else ('local', area)
        with the area holding most of the intra-area motion."""
        areas = np.array(self.areas)
        a1, a2 = sorted(set(self.areas))[:2]
        s = {}
        for a in (a1, a2):
            sel = areas == a
            s[a] = np.sum(M[sel] * shape[sel]) / np.sum(M[sel])
        coi = np.array([s[a] for a in areas])
        e_inter = np.sum(M * np.abs(coi) ** 2)
        e_intra = np.sum(M * np.abs(shape - coi) ** 2)
        if e_inter > e_intra and np.real(s[a1] * np.conj(s[a2])) < 0:
            return "inter-area", None
        e_area = {a: np.sum((M * np.abs(shape - coi) ** 2)[areas == a]) for a in (a1, a2)}
        hi, lo = sorted((a1, a2), key=e_area.get, reverse=True)
        # Nearly symmetric areas give nearly equal local frequencies whose eigenvectors mix the
        # two areas; then no single area is named.
        return "local", (int(hi) if e_area[hi] > LOCAL_AREA_RATIO * e_area[lo] else None)

    # ------------------------------------------------------------------ coordinates and design
    def relative_coordinates(self, ref: Optional[int] = None):
        """Relative-angle coordinates that remove the zero eigenvalue of the absolute angles.

        Parameters
        ----------
        ref : int, optional
            Reference machine (0-based); default ``self.ref``.

        Returns
        -------
        T : (n - 1, n) tensor
            ``z = T dx``: ``[delta_i - delta_ref (i != ref), omega_1..N, Eq_1..N, Efd]``.
        T_right : (n, n - 1) tensor
            ``T T_right = I`` (puts ``delta_ref = 0``).
        names : list of str
        """
        ref = self.ref if ref is None else self._check_ref(ref)
        N, n = self.n_machines, self.n
        others = [i for i in range(N) if i != ref]
        T = torch.zeros(n - 1, n, dtype=self.dtype, device=self.device)
        Tr = torch.zeros(n, n - 1, dtype=self.dtype, device=self.device)
        for r, i in enumerate(others):
            T[r, i], T[r, ref] = 1.0, -1.0
            Tr[i, r] = 1.0
        T[N - 1:, N:] = torch.eye(n - N, dtype=self.dtype, device=self.device)
        Tr[N:, N - 1:] = torch.eye(n - N, dtype=self.dtype, device=self.device)
        names = [f"delta{i + 1}-{ref + 1}" for i in others] + self.state_names[N:]
        return T, Tr, names

    def reduced(self, ref: Optional[int] = None) -> ReducedLinearModel:
        """Linearised model in relative-angle coordinates: ``A_red = T A T_right``, ``B_red = T B``.

        Exact because ``A`` maps the common-angle direction (the null space of ``T``) to zero.
        The common speed still gives one zero eigenvalue when ``D = 0`` (no governor); it is
        controllable through the constant-impedance loads, so the LQR problem with ``Q`` weighting
        the speeds is well posed.
        """
        ref = self.ref if ref is None else self._check_ref(ref)
        A, B = self.linearize()
        T, Tr, names = self.relative_coordinates(ref)
        return ReducedLinearModel(A=T @ A @ Tr, B=T @ B, T=T, T_right=Tr, state_names=names, ref=ref)

    def to_reduced(self, x: torch.Tensor, ref: Optional[int] = None) -> torch.Tensor:
        """Absolute states ``(*batch, n)`` -> reduced deviations ``z = T (x - x_eq)`` ``(*batch, n - 1)``."""
        self._check(x, None)
        T, _, _ = self.relative_coordinates(ref)
        return (x - self.x_eq.to(x)) @ T.to(x).T

    def from_reduced(self, z: torch.Tensor, ref: Optional[int] = None) -> torch.Tensor:
        """Reduced deviations ``(*batch, n - 1)`` -> absolute states with ``delta_ref = delta_ref,eq``."""
        if not isinstance(z, torch.Tensor) or z.shape[-1:] != (self.n - 1,):
            raise ShapeError(f"z: expected shape (*batch, {self.n - 1}), got {getattr(z, 'shape', type(z))}")
        _, Tr, _ = self.relative_coordinates(ref)
        return self.x_eq.to(z) + z @ Tr.to(z).T

    def reduced_plant(self, ref: Optional[int] = None) -> "ReducedGridPlant":
        """The nonlinear grid in the ``n - 1`` relative coordinates, as a plant for the core simulator.

        ``z' = T f(x_eq + T_right z, v)``: exact, because ``f`` does not change under a common
        angle shift (``T_right z`` differs from the true deviation only by one). ``z = 0`` is the
        equilibrium; ``u = -K z`` with ``K`` of shape ``(m, n - 1)``.
        """
        return ReducedGridPlant(self, self.ref if ref is None else self._check_ref(ref))

    def _weights(self, angle, speed, eq, efd):
        for nm, w in (("angle", angle), ("speed", speed), ("eq", eq), ("efd", efd)):
            if not (w >= 0):
                raise ParameterError(f"{nm}: expected a non-negative weight, got {w!r}")

    def _blocks(self, Q, speed, eq, efd):
        N = self.n_machines
        Q[N - 1:2 * N - 1, N - 1:2 * N - 1] = speed * torch.eye(N, dtype=self.dtype, device=self.device)
        Q[2 * N - 1:3 * N - 1, 2 * N - 1:3 * N - 1] = eq * torch.eye(N, dtype=self.dtype, device=self.device)
        Q[3 * N - 1:, 3 * N - 1:] = efd * torch.eye(self.m, dtype=self.dtype, device=self.device)
        return Q

    def _coords(self, Q, T, coords):
        if coords == "reduced":
            return Q
        if coords == "full":
            return T.T @ Q @ T
        raise ParameterError(f"coords: got {coords!r}; expected 'reduced' or 'full'")

    def Q_paper(self, *, angle: float = 1.0, speed: float = 1.0, eq: float = 1.0, efd: float = 1.0,
                ref: Optional[int] = None, coords: str = "reduced") -> torch.Tensor:
        """State weight: angle differences plus the energy of the other states.

        ``z'Qz = angle * sum_{i<j} (delta_i - delta_j)^2 + speed * |omega|^2 + eq * |Eq|^2 + efd * |Efd|^2``.

        Parameters
        ----------
        coords : {"reduced", "full"}
            ``(n - 1, n - 1)`` in the coordinates of :meth:`relative_coordinates` or ``(n, n)`` on
            absolute deviations (``T' Q T``, singular along the common angle).
        """
        self._weights(angle, speed, eq, efd)
        N = self.n_machines
        T, Tr, _ = self.relative_coordinates(ref)
        Lap = N * torch.eye(N, dtype=self.dtype, device=self.device) - torch.ones(N, N, dtype=self.dtype, device=self.device)
        S = Tr[:N, :N - 1]                                 # delta = S z_delta (delta_ref = 0)
        Q = torch.zeros(self.n - 1, self.n - 1, dtype=self.dtype, device=self.device)
        Q[:N - 1, :N - 1] = angle * (S.T @ Lap @ S)
        return self._coords(self._blocks(Q, speed, eq, efd), T, coords)

    def Q_diagonal(self, *, angle: float = 1.0, speed: float = 1.0, eq: float = 1.0, efd: float = 1.0,
                   ref: Optional[int] = None, coords: str = "reduced") -> torch.Tensor:
        """Diagonal state weight in the relative coordinates:
        ``z'Qz = angle * sum_{i != ref} (delta_i - delta_ref)^2 + speed * |omega|^2 + eq * |Eq|^2 + efd * |Efd|^2``.

        Returns ``(n - 1, n - 1)`` (``coords="reduced"``) or ``T' Q T`` ``(n, n)`` (``"full"``).
        """
        self._weights(angle, speed, eq, efd)
        N = self.n_machines
        T, _, _ = self.relative_coordinates(ref)
        Q = torch.zeros(self.n - 1, self.n - 1, dtype=self.dtype, device=self.device)
        Q[:N - 1, :N - 1] = angle * torch.eye(N - 1, dtype=self.dtype, device=self.device)
        return self._coords(self._blocks(Q, speed, eq, efd), T, coords)

    def stabilizing_gain(self, *, k_stab: float = 20.0, ref: Optional[int] = None, coords: str = "reduced"
                         ) -> torch.Tensor:
        """Initial gain a designer has without the model: each unit's speed stabiliser.

        A conventional PSS feeds the unit's own speed deviation to its AVR reference,
        ``v_i = k_stab * omega_i / ws`` (speed in pu, Kundur's Example 12.6 stabiliser gain
        ``K_STAB = 20`` by default), here without its washout and lead-lag filters so that it is
        a static state feedback ``v = -K0 z``. Decentralised: the exciter of machine ``i`` uses only
        ``omega_i``.

        Returns
        -------
        K0 : (m, n - 1) tensor (``coords="reduced"``) or (m, n) (``coords="full"``)
        """
        K = torch.zeros(self.m, self.n, dtype=self.dtype, device=self.device)
        K[torch.arange(self.m, device=self.device), self.n_machines + self._exc_index] = -float(k_stab) / self.ws
        if coords == "full":
            return K
        if coords == "reduced":
            _, Tr, _ = self.relative_coordinates(ref)
            return K @ Tr
        raise ParameterError(f"coords: got {coords!r}; expected 'reduced' or 'full'")

    def network_voltages(self, x: torch.Tensor) -> np.ndarray:
        """Bus voltage phasors (complex ndarray, ``(n_bus,)``) at a single state ``x`` (n,), from
        the reduction's voltage map; for checks and reports, not differentiable."""
        N = self.n_machines
        alg = self.algebraic(x)
        delta = x[0:N].detach().numpy()
        E = (alg["Ed"].detach().numpy() + 1j * x[2 * N:3 * N].detach().numpy()) * np.exp(1j * (delta - np.pi / 2))
        return self._V_map @ E


class ReducedGridPlant:
    """Nonlinear grid on reduced deviations ``z = T (x - x_eq)`` (see :meth:`FluxDecayGrid.reduced_plant`).

    Attributes
    ----------
    n, m : int
        ``grid.n - 1``, ``grid.m``.
    grid : FluxDecayGrid
    T, T_right : (n, grid.n), (grid.n, n) tensors
    state_names : list of str
    dtype : torch.dtype
    device : torch.device (the grid's)
    """

    def __init__(self, grid: FluxDecayGrid, ref: int = 0):
        self.grid = grid
        self.ref = ref
        self.T, self.T_right, self.state_names = grid.relative_coordinates(ref)
        self.n = self.T.shape[0]
        self.m = grid.m
        self.dtype = grid.dtype
        self.device = grid.device

    def f(self, t, z: torch.Tensor, v: Optional[torch.Tensor] = None) -> torch.Tensor:
        """``dz/dt`` for ``z (*batch, n)``, ``v (*batch, m)`` -> ``(*batch, n)``."""
        if not isinstance(z, torch.Tensor) or z.shape[-1:] != (self.n,):
            raise ShapeError(f"z: expected a tensor of shape (*batch, {self.n}), got "
                             f"{tuple(z.shape) if isinstance(z, torch.Tensor) else type(z)}")
        x = self.grid.x_eq.to(z) + z @ self.T_right.to(z).T
        return self.grid.f(t, x, v) @ self.T.to(z).T

    def linearize(self):
        """``(A (n, n), B (n, m))`` at ``z = 0`` by autograd."""
        z = torch.zeros(self.n, dtype=self.dtype, device=self.device)
        v = torch.zeros(self.m, dtype=self.dtype, device=self.device)
        return _jacobian(lambda zz, vv: self.f(0.0, zz, vv), z, v)


def _jacobian(fun, x: torch.Tensor, v: torch.Tensor):
    """Jacobians ``(d fun / dx (n_out, n), d fun / dv (n_out, m))`` of ``fun(x (n,), v (m,)) -> (n_out,)``.

    Reverse mode, as ``torch.func.jacrev(fun, argnums=(0, 1))(x, v)`` computes them and bit for bit equal
    to it (checked in tests/test_kundur.py): one backward pass per output row, vectorised by
    ``torch.func.vmap`` over the rows of the identity, with ``create_graph=True`` as ``jacrev`` runs its
    backward (``linalg.solve``'s backward then solves with ``A^H`` again instead of reusing the LU factors,
    which moves the result at rounding level). Calling ``torch.autograd.grad`` directly spares the import of
    ``torch._dynamo`` that ``jacrev`` triggers (1.5-3 s of CPU on first use).
    """
    x = x.detach().requires_grad_(True)
    v = v.detach().requires_grad_(True)
    with torch.enable_grad():
        y = fun(x, v)
    eye = torch.eye(y.shape[-1], dtype=y.dtype, device=y.device)
    A, B = torch.func.vmap(lambda g: torch.autograd.grad(y, (x, v), g, retain_graph=True, create_graph=True,
                                                          materialize_grads=True))(eye)
    return A.detach(), B.detach()
