"""torch LQR / CARE / Lyapunov against python-control and scipy; vec and symmetric-reduction identities."""
import warnings

import control
import numpy as np
import pytest
import scipy.linalg as sla
import torch

from arrl_torch import (CARESolution, LinearSystem, LQRSolution, ParameterError, ShapeError, StabilityError,
                        WeightError, care, kleinman, lqr, lyap, lyap_cost)
from arrl_torch.linalg import full_to_sym, sym_quad, sym_to_full, sym_weights, unvec, vec

from conftest import random_stable_system, random_unstable_system

LQR_RTOL = 1e-10        # agreement required with python-control; the Newton-polished CARE reaches ~1e-14
LYAP_RTOL = 1e-11       # one n^2 x n^2 solve against scipy's Bartels-Stewart, n = 7
T = torch.float64


@pytest.mark.parametrize("n, m, seed", [(2, 1, 0), (6, 6, 1), (16, 4, 2), (9, 3, 3), (30, 7, 4)])
def test_lqr_matches_python_control(n, m, seed):
    A, B = random_unstable_system(n, m, seed)
    g = np.random.default_rng(seed + 100)
    Mq = g.standard_normal((n, n)); Q = Mq @ Mq.T / n + 0.1 * np.eye(n)
    Mr = g.standard_normal((m, m)); R = Mr @ Mr.T / m + 0.5 * np.eye(m)
    K_ref, P_ref, _ = control.lqr(A, B, Q, R)
    sol = lqr(torch.tensor(A), torch.tensor(B), torch.tensor(Q), torch.tensor(R))
    np.testing.assert_allclose(sol.K.numpy(), K_ref, rtol=0, atol=LQR_RTOL * np.abs(K_ref).max())
    np.testing.assert_allclose(sol.P.numpy(), P_ref, rtol=0, atol=LQR_RTOL * np.abs(P_ref).max())
    assert sol.poles.real.max() < 0


def test_care_matches_scipy_and_batch_equals_loop():
    sys_ = [random_unstable_system(5, 2, s) for s in range(4)]
    A = torch.tensor(np.stack([a for a, _ in sys_])); B = torch.tensor(np.stack([b for _, b in sys_]))
    Q, R = torch.eye(5, dtype=T), 2 * torch.eye(2, dtype=T)
    P = care(A, B, Q, R).X
    for i, (a, b) in enumerate(sys_):
        P_ref = sla.solve_continuous_are(a, b, np.eye(5), 2 * np.eye(2))
        np.testing.assert_allclose(P[i].numpy(), P_ref, rtol=0, atol=LQR_RTOL * np.abs(P_ref).max())
        np.testing.assert_allclose(P[i].numpy(), care(A[i], B[i], Q, R).X.numpy(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("n, m, seed, identity_R", [(4, 2, 11, False), (6, 3, 12, True)])
def test_care_returns_what_control_care_returns(n, m, seed, identity_R):
    """(X, L, G) in python-control's order and meaning: G = R^-1 B'X, L = eig(A - B G); R defaults to I."""
    A, B = random_unstable_system(n, m, seed)
    g = np.random.default_rng(seed)
    Mq = g.standard_normal((n, n)); Q = Mq @ Mq.T / n + 0.1 * np.eye(n)
    R = np.eye(m) if identity_R else np.diag(np.arange(1.0, m + 1))
    X_ref, L_ref, G_ref = control.care(A, B, Q, None if identity_R else R)
    args = (torch.tensor(A), torch.tensor(B), torch.tensor(Q)) + (() if identity_R else (torch.tensor(R),))
    sol = care(*args)
    assert isinstance(sol, CARESolution) and sol._fields == ("X", "L", "G")
    X, L, G = sol
    np.testing.assert_allclose(X.numpy(), X_ref, rtol=0, atol=LQR_RTOL * np.abs(X_ref).max())
    np.testing.assert_allclose(G.numpy(), G_ref, rtol=0, atol=LQR_RTOL * np.abs(G_ref).max())
    np.testing.assert_allclose(np.sort_complex(L.numpy()), np.sort_complex(L_ref), rtol=1e-9)


def test_lyap_cost_is_control_lyap_of_the_transpose():
    """lyap_cost(A, Q) solves A'X + XA + Q = 0, i.e. control.lyap(A', Q); A non-symmetric."""
    A, _ = random_stable_system(7, 1, 5)
    Q = np.diag(np.arange(1.0, 8.0))
    X = lyap_cost(torch.tensor(A), torch.tensor(Q)).numpy()
    np.testing.assert_allclose(X, control.lyap(A.T, Q), rtol=LYAP_RTOL, atol=1e-12)
    np.testing.assert_allclose(X, sla.solve_continuous_lyapunov(A.T, -Q), rtol=LYAP_RTOL, atol=1e-12)
    assert np.abs(A.T @ X + X @ A + Q).max() < 1e-11 * np.abs(Q).max()


def test_lyap_is_a_deprecated_alias_of_lyap_cost():
    A, _ = random_stable_system(4, 1, 6)
    Q = np.eye(4)
    with pytest.warns(DeprecationWarning, match="lyap_cost"):
        X = lyap(torch.tensor(A), torch.tensor(Q))
    torch.testing.assert_close(X, lyap_cost(torch.tensor(A), torch.tensor(Q)), rtol=0, atol=0)
    # The old meaning is kept (A'X + XA + Q = 0), which differs from control.lyap for non-symmetric A.
    assert np.abs(X.numpy() - control.lyap(A, Q)).max() > 1e-3


@pytest.mark.parametrize("form", ["LinearSystem", "StateSpace", "keywords"])
def test_lqr_accepts_a_system_like_control_lqr(form):
    A, B = random_unstable_system(5, 2, 13)
    Q, R = np.eye(5), np.diag([1.0, 3.0])
    K_ref, S_ref, E_ref = control.lqr(control.ss(A, B, np.eye(5), 0), Q, R)
    if form == "LinearSystem":
        sol = lqr(LinearSystem(torch.tensor(A), torch.tensor(B)), torch.tensor(Q), torch.tensor(R))
    elif form == "StateSpace":
        sol = lqr(control.ss(A, B, np.eye(5), 0), Q, R)
    else:
        sol = lqr(LinearSystem(torch.tensor(A), torch.tensor(B)), Q=torch.tensor(Q), R=torch.tensor(R))
    assert isinstance(sol, LQRSolution)
    K, S, E = sol
    np.testing.assert_allclose(K.numpy(), K_ref, rtol=0, atol=LQR_RTOL * np.abs(K_ref).max())
    np.testing.assert_allclose(S.numpy(), S_ref, rtol=0, atol=LQR_RTOL * np.abs(S_ref).max())
    np.testing.assert_allclose(np.sort_complex(E.numpy()), np.sort_complex(E_ref), rtol=1e-9)


def test_lqr_system_form_bad_input():
    A, B = random_stable_system(3, 1, 0)
    system = LinearSystem(torch.tensor(A), torch.tensor(B))
    I3, I1 = torch.eye(3, dtype=T), torch.eye(1, dtype=T)
    with pytest.raises(ParameterError, match="both weights"):
        lqr(system, I3)
    with pytest.raises(ParameterError, match="cross weight N"):
        lqr(system, I3, I1, torch.zeros(3, 1, dtype=T))
    with pytest.raises(ParameterError, match="discrete-time"):
        lqr(control.ss(A, B, np.eye(3), 0, dt=0.1), np.eye(3), np.eye(1))
    with pytest.raises(ParameterError, match=r"lqr\(A, B, Q, R\)"):
        lqr(torch.tensor(A), torch.tensor(B), I3)


def test_no_deprecation_warning_from_the_current_api():
    A, B = random_unstable_system(3, 2, 9)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        lqr(torch.tensor(A), torch.tensor(B), torch.eye(3, dtype=T), torch.eye(2, dtype=T))
        care(torch.tensor(A), torch.tensor(B), torch.eye(3, dtype=T))
        kleinman(torch.tensor(A) - 3 * torch.eye(3, dtype=T), torch.tensor(B), torch.eye(3, dtype=T),
                 torch.eye(2, dtype=T), torch.zeros(2, 3, dtype=T), iterations=2)


def test_lqr_gradcheck():
    A, B = random_unstable_system(3, 2, 7)
    A = torch.tensor(A, requires_grad=True); B = torch.tensor(B, requires_grad=True)
    Q = torch.eye(3, dtype=T, requires_grad=True); R = torch.eye(2, dtype=T)
    assert torch.autograd.gradcheck(lambda A, B, Q: lqr(A, B, 0.5 * (Q + Q.T), R).K, (A, B, Q))


def test_kleinman_converges_to_lqr():
    A, B = random_stable_system(4, 2, 8)
    Kh, _ = kleinman(torch.tensor(A), torch.tensor(B), torch.eye(4, dtype=T), torch.eye(2, dtype=T),
                     torch.zeros(2, 4, dtype=T), iterations=15)
    K_ref, _, _ = control.lqr(A, B, np.eye(4), np.eye(2))
    np.testing.assert_allclose(Kh[-1].numpy(), K_ref, rtol=1e-10, atol=1e-12)


def test_vec_is_column_stacking_and_kron_identity():
    g = torch.Generator().manual_seed(0)
    A, X, B = (torch.randn(s, generator=g, dtype=T) for s in ((3, 4), (4, 5), (5, 2)))
    M = torch.arange(6.0).reshape(2, 3)
    assert vec(M).tolist() == [0.0, 3.0, 1.0, 4.0, 2.0, 5.0]
    assert torch.equal(unvec(vec(M), 2, 3), M)
    # vec(A X B) = (B' (x) A) vec(X), column-stacking (Kronecker identity behind the paper's eq. (7)).
    torch.testing.assert_close(vec(A @ X @ B), torch.kron(B.T.contiguous(), A) @ vec(X), rtol=1e-13, atol=1e-13)


def test_symmetric_reduction_identity():
    g = torch.Generator().manual_seed(1)
    n = 5
    x = torch.randn(7, n, generator=g, dtype=T)
    M = torch.randn(n, n, generator=g, dtype=T); P = M + M.T
    quad = torch.einsum("bi,ij,bj->b", x, P, x)
    torch.testing.assert_close(sym_quad(x) @ (sym_weights(n) * full_to_sym(P)), quad, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(sym_to_full(full_to_sym(P), n), P)


@pytest.mark.parametrize("n", [0, 1, 6, 32, 33])
def test_sym_quad_is_the_upper_triangle_of_the_outer_product(n):
    """Both ways sym_quad forms the products (by slices for 1 <= n <= 32, by index otherwise) give the row-major
    upper triangle of x x' exactly, batched and strided, with and without autograd; its gradient passes gradcheck,
    and forward-mode AD and vmap go through it (its Jacobian is d(x_a x_b)/dx_c = delta_ac x_b + x_a delta_bc)."""
    g = torch.Generator().manual_seed(n)
    x = torch.randn(3, 5, 2 * n, generator=g, dtype=T)[..., ::2]          # strided last dim
    iu = np.triu_indices(n)
    ref = (x.unsqueeze(-1) * x.unsqueeze(-2))[..., iu[0], iu[1]]
    assert torch.equal(sym_quad(x), ref)
    xg = x[0, :2].clone().requires_grad_()
    assert torch.equal(sym_quad(xg).detach(), ref[0, :2])
    if n == 0:
        return
    assert torch.autograd.gradcheck(sym_quad, (xg,))
    v = x[0, 0]
    eye = torch.eye(n, dtype=T)
    jac = eye[iu[0]] * v[iu[1], None] + v[iu[0], None] * eye[iu[1]]
    torch.testing.assert_close(torch.func.jacfwd(sym_quad)(v), jac, rtol=0, atol=0)
    assert torch.equal(torch.func.vmap(sym_quad)(x[0]), ref[0])


def test_lqr_bad_input():
    A, B = random_stable_system(3, 1, 0)
    A, B = torch.tensor(A), torch.tensor(B)
    with pytest.raises(ShapeError, match="B: expected shape"):
        lqr(A, B.T, torch.eye(3, dtype=T), torch.eye(1, dtype=T))
    with pytest.raises(WeightError, match="R: expected a positive definite"):
        lqr(A, B, torch.eye(3, dtype=T), -torch.eye(1, dtype=T))
    with pytest.raises(WeightError, match="Q: expected a symmetric"):
        lqr(A, B, torch.tensor([[1.0, 2.0, 0], [0, 1, 0], [0, 0, 1]], dtype=T), torch.eye(1, dtype=T))
    with pytest.raises(WeightError, match="Q: expected a positive semi-definite"):
        lqr(A, B, -torch.eye(3, dtype=T), torch.eye(1, dtype=T))
    with pytest.raises(ShapeError, match="Q: expected shape"):
        lqr(A, B, torch.eye(4, dtype=T), torch.eye(1, dtype=T))
    with pytest.raises(StabilityError, match="imaginary axis"):
        lqr(torch.zeros(2, 2, dtype=T), torch.tensor([[1.0], [0.0]], dtype=T), torch.eye(2, dtype=T),
            torch.eye(1, dtype=T))


def test_symmetry_is_relative_to_norm():
    """A large symmetric Q with rounding-level asymmetry is accepted (scipy's convention)."""
    A, B = random_stable_system(3, 1, 0)
    Q = 1e8 * torch.eye(3, dtype=T); Q[0, 1] += 1e-4
    lqr(torch.tensor(A), torch.tensor(B), 0.5 * (Q + Q.T) + torch.tensor([[0, 1e-9, 0], [0, 0, 0], [0, 0, 0]], dtype=T),
        torch.eye(1, dtype=T))
