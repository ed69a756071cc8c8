"""The nonlinear-grid part of experiments/camouflage_design.py (--system kundur), on seeded stand-in designs in the
--quick configuration of the assessment: the results entry, its figure and its report section."""
import pathlib
import sys

import pytest
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import camouflage_design as cd  # noqa: E402
from _camouflage_report import _nonlinear_section  # noqa: E402

from arrl_torch import ParameterError  # noqa: E402
from arrl_torch.design.stackelberg import secret_builder  # noqa: E402

DT = dict(dtype=torch.float64)


@pytest.fixture(scope="module")
def study():
    P = cd.design_problem("kundur", eps=1.0, substeps=2, substeps_eval=20, attack_dt_eval=0.02)
    g = torch.Generator().manual_seed(0)
    mask = cd.coupling_mask(P)[..., None]
    build = cd.fourier_builder(P, exact=True, substeps=20)
    cams = {"none": None, "paper": cd.paper_design(P),
            "constant": cd.ConstantCamouflage(-P.K_explore[None], P.gamma, exact=True)}
    for k in ("random_fourier", "optimized_id", "optimized_game"):
        cams[k] = build([torch.randn(1, P.m, P.n, 5, generator=g, **DT) * mask])
    results = {k: dict(attacker_id_error_ls=0.1, arrl_rel_error=1e-7, detection_time=None) for k in cams}
    # the Stackelberg design as run_certified hands it back: one draw of a secret of +-C and a shared harmonic part
    C = torch.randn(1, P.m, P.n, generator=g, **DT) * mask[..., 0]
    H = 0.1 * torch.randn(P.m, P.n, 4, generator=g, **DT) * mask
    secret = secret_builder(P, mask[..., 0], exact=True, substeps=20)([torch.cat([C, -C]), H])
    cams["stackelberg"] = secret.draw(0)
    nl, objs = cd.nonlinear_study(P, cams, results, True, 0, lambda msg: None)
    return P, cams, nl, objs, secret


def test_entry(study):
    P, cams, nl, _, _ = study
    assert sorted(nl["designs"]) == sorted(cd.DESIGNS + ("stackelberg",)) == sorted(cd.NONLINEAR_DESIGNS)
    assert nl["reference"].startswith("scipy")
    for name, r in nl["designs"].items():
        for key in ("reduced_arrl_K_error", "eavesdropper_error", "attack_detected", "detection_time_s", "iss_margin"):
            assert key in r, (name, key)
        assert r["iss_respected"] and 0 <= r["iss_margin"] <= 1
        assert r["sup_norm_F"] <= P.gamma * (1 + 1e-9)
    # without camouflage the pair's eavesdropper sees the linearisation (the nonlinear bias cancels); a constant
    # camouflage F0 is read as A + B F0
    assert nl["designs"]["none"]["eavesdropper_error"] < 1e-4
    F0 = cams["constant"](torch.tensor(0.0, **DT)).reshape(P.m, P.n)
    assert nl["designs"]["constant"]["eavesdropper_error"] == pytest.approx(
        float(torch.linalg.matrix_norm(P.B @ F0) / torch.linalg.matrix_norm(P.A)), rel=1e-2)
    assert nl["state_bound"]["small_gain_ratio"] > 1 and nl["state_bound"]["bound"] is None


def test_figure_and_section(study, tmp_path):
    P, _, nl, objs, _ = study
    caps = cd.nonlinear_figure(tmp_path, P, nl, objs)
    assert list(caps) == ["nonlinear.png"] and (tmp_path / "nonlinear.png").stat().st_size > 0
    text = "\n".join(_nonlinear_section(P, dict(nonlinear=nl)))
    assert "## The designs on the nonlinear grid" in text and " True" not in text and " False" not in text
    for name in cd.NONLINEAR_DESIGNS:
        assert f"| {name} |" in text


def test_stackelberg_draw_on_the_nonlinear_grid(study):
    """The Stackelberg draw is s (C_0 + H(t)) with the secret's common scale (by hand from its parts); on the
    nonlinear grid its ISS ratio, recomputed from the recorded +u0 trajectory, is the reported one; its linear
    entry is measured (not copied from the stand-in results)."""
    P, cams, nl, objs, secret = study
    t = torch.linspace(0.0, 8.0, 33, **DT)
    H = secret.time_part.raw_grid(t)
    by_hand = secret.scale * (secret.C[0] + H)
    assert torch.allclose(cams["stackelberg"].grid_values(t), by_hand, rtol=1e-13, atol=0)
    assert torch.allclose(torch.stack([cams["stackelberg"](tk) for tk in t]), by_hand, rtol=1e-13, atol=0)
    with pytest.raises(ParameterError, match="draw index"):
        secret.draw(secret.N)
    r = nl["designs"]["stackelberg"]
    assert r["sup_norm_F"] <= P.gamma * (1 + 1e-9) and r["iss_respected"]
    # ||psi|| / (gamma ||z||) at the sample times of the +u0 run (psi = F(t) z): below the stage maximum reported
    d = objs["names"].index("stackelberg")
    z = objs["z_plus"][d]
    ts = objs["t"]
    psi = torch.einsum("tij,tj->ti", cams["stackelberg"].grid_values(ts), z)
    nz = torch.linalg.vector_norm(z, dim=-1)
    ok = nz > 0
    ratio = float((torch.linalg.vector_norm(psi, dim=-1)[ok] / (P.gamma * nz[ok])).max())
    assert 0 < ratio <= r["iss_ratio"] * (1 + 1e-12) <= 1 + 1e-9
    assert nl["linear"]["stackelberg"]["attacker_id_error_ls"] != 0.1
    assert nl["linear"]["stackelberg"]["arrl_rel_error"] is None
