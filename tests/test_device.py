"""Outputs follow the inputs' dtype and device.

(a) A static check (``ast``) that every tensor constructor in the package names its ``device=``: a
constructor without one builds on the CPU whatever its inputs' device. A call whose tensor is moved to the
device right after (seeded draws on a CPU generator, the same on every device, then ``.to(device)``) is
allowed when its line, or the line above it, carries a ``# device: moved`` comment.
(b) The batched paths run in float32 and return float32 (a constructor that omits dtype or device would
promote or fail here).
"""
import ast
import pathlib

import pytest
import torch

from arrl_torch import (AttackSignal, SumOfSines, consensus_network, identify_ls, interval_data, learn,
                        paper_camouflage, simulate, simulate_covert_attack)

PKG = pathlib.Path(__file__).resolve().parents[1] / "arrl_torch"
CONSTRUCTORS = {"zeros", "ones", "eye", "full", "arange", "linspace", "logspace", "tensor", "empty", "rand", "randn",
                "randint"}
MARKER = "# device: moved"
# Modules that build tensors without device= (none today); remove an entry once its module passes,
# test_not_excluded_needlessly says when.
EXCLUDED: set = set()


def _offences(path: pathlib.Path) -> list:
    text = path.read_text()
    lines = text.splitlines()
    out = []
    for node in ast.walk(ast.parse(text)):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and isinstance(node.func.value, ast.Name) and node.func.value.id == "torch"
                and node.func.attr in CONSTRUCTORS):
            continue
        # ``device=`` given, or forwarded with ``**kw`` (the caller's dict carries it)
        if any(k.arg == "device" or k.arg is None for k in node.keywords):
            continue
        here = lines[node.lineno - 1]
        above = lines[node.lineno - 2] if node.lineno > 1 else ""
        if MARKER in here or MARKER in above.strip()[:len(MARKER)]:
            continue
        out.append(f"{path.relative_to(PKG)}:{node.lineno}: torch.{node.func.attr}(...) without device=")
    return out


def _modules():
    return sorted(PKG.rglob("*.py"))


def test_every_tensor_constructor_names_its_device():
    bad = [o for p in _modules() if str(p.relative_to(PKG)) not in EXCLUDED for o in _offences(p)]
    assert not bad, "\n".join(bad)


def test_every_least_squares_names_its_driver():
    # torch.linalg.lstsq's CPU default ("gelsy", QR with column pivoting) gave results differing at the rounding
    # level from call to call on the same input: every call in the package names a reproducible driver.
    bad = []
    for p in _modules():
        for node in ast.walk(ast.parse(p.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "lstsq"
                    and isinstance(node.func.value, ast.Attribute) and node.func.value.attr == "linalg"
                    and not any(k.arg == "driver" for k in node.keywords)):
                bad.append(f"{p.relative_to(PKG)}:{node.lineno}: torch.linalg.lstsq(...) without driver=")
    assert not bad, "\n".join(bad)


def test_not_excluded_needlessly():
    clean = [m for m in EXCLUDED if (PKG / m).exists() and not _offences(PKG / m)]
    assert not clean, f"these modules now pass the device check: remove them from EXCLUDED: {clean}"


def test_the_check_catches_an_offence(tmp_path):
    f = PKG / "_device_probe_tmp.py"
    assert not f.exists()
    try:
        f.write_text("import torch\nx = torch.zeros(3, dtype=torch.float64)\n"
                     "y = torch.ones(2, device=x.device)\n# device: moved\nz = torch.randn(2).to(x.device)\n")
        assert [o.split(":")[1] for o in _offences(f)] == ["2"]
    finally:
        f.unlink()


# ------------------------------------------------------------------------------------------------ float32 paths
F32 = torch.float32


def _plant32():
    system, setup = consensus_network("table", dtype=F32)
    return system, setup


def test_simulate_interval_data_learn_keep_float32():
    system, setup = _plant32()
    assert system.A.dtype == F32
    probe = SumOfSines.random(system.m, n_sines=20, band=(1.0, 100.0), seed=0, batch_shape=(2,), dtype=F32)
    x0 = setup["x0"].expand(2, -1)
    traj = simulate(system, x0, dt=0.01, n_samples=200, substeps=5, probe=probe,
                    camouflage=paper_camouflage(system.n, dtype=F32))
    assert traj.x.dtype == F32 and traj.x.shape[0] == 2
    data = interval_data(traj)
    for name in ("dxx", "Ixx", "Ixu", "Ixpsi", "dx", "Ix", "Iu", "Ipsi"):
        assert getattr(data, name).dtype == F32, name
    res = learn(data, setup["Q"], setup["R"], setup["K0"], algorithm="reduced", tol=1e-4, max_iter=30,
                check_stability=False)
    assert res.K.dtype == F32 and res.K.shape == (2, system.m, system.n)
    assert bool(torch.isfinite(res.K).all())
    model = identify_ls(data)
    assert model.A.dtype == F32 and model.B.dtype == F32 and model.A.shape == (2, system.n, system.n)


def test_covert_attack_keeps_float32():
    system, setup = _plant32()
    K = 0.5 * torch.eye(6, dtype=F32).expand(3, 6, 6)
    att = AttackSignal("sines", 6, amplitude=5.0, start=3.0, seed=0, dtype=F32)
    x0 = setup["x0"].expand(3, -1)
    run = simulate_covert_attack(system, x0, K, system.A, system.B, att, t_start=2.0, T_end=5.0)
    for name in ("x", "x_tilde", "xbar", "u", "zeta", "x_attack_free"):
        assert getattr(run, name).dtype == F32, name
    assert run.x.shape[0] == 3 and run.t.dtype == F32


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_simulate_and_learn_on_cuda():
    system, setup = consensus_network("table", device="cuda")
    probe = SumOfSines.random(system.m, seed=0, device="cuda")
    traj = simulate(system, setup["x0"], dt=0.01, n_samples=200, substeps=5, probe=probe)
    res = learn(interval_data(traj), setup["Q"], setup["R"], setup["K0"], algorithm="reduced")
    assert res.K.device.type == "cuda"
