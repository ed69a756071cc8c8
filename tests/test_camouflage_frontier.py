"""The full run's designer frontier (experiments/_camouflage_certified.py ``frontier``) on the consensus network at
twice the paper's budget: every point's secret is projected on the admissible supports (docs/theory.md, section
14.4), and the explorations' feasibility is reported."""
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))


@pytest.fixture(scope="module")
def rows():
    import camouflage_design as cd
    from _camouflage_certified import frontier
    cfg = cd.config(True, "consensus")
    P = cd.design_problem("consensus", eps=1e-3, substeps=2, substeps_eval=cfg["substeps_eval"],
                          attack_dt_eval=cfg["attack_dt_eval"])
    return P, frontier(P, dict(frontier=(2.0,), attack_dt=0.1), cd.coupling_mask(P), 0, lambda msg: None)


def test_frontier_points_are_admissible(rows):
    P, front = rows
    A = P.A.numpy()
    for fam, (z,) in front.items():
        assert z["support_abscissa"] <= z["cap"] + 1e-12, fam
        assert 0.0 < z["shrink"] <= 1.0 and isinstance(z["feasible"], bool)
        assert z["certified"] is not None and np.isfinite(z["certified"]), fam
        # the certificate covers the real plant: at least the damage of the class best response
        assert z["certified"] >= z["class_best_response"] * (1 - 1e-9), fam
    # with +-2C at twice the paper's budget the constant secret's alternative plants pass the cap unless shrunk;
    # the cap, by hand: max(abscissa(A), 0) + ln 10 / (2 T_w) (the real plant sits at abscissa 0)
    z = front["constant"][0]
    assert z["shrink"] < 1.0
    assert z["cap"] == pytest.approx(max(np.linalg.eigvals(A).real.max(), 0.0) + np.log(10) / (2 * P.T_window),
                                     rel=1e-9, abs=1e-12)
