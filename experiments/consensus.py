"""The consensus study of the paper (Sec. VI-A) end to end: learning, eavesdropping, covert attack, detection.

Usage::

    python experiments/consensus.py --out results/consensus [--quick] [--variant table|printed]
        [--attacker ls|worst_case] [--attack sines|step|ramp] [--amplitude A] [--seed S]

Timeline (both designs): exploration 0-2 s (sum of sines, 200 samples at 0.01 s; ARRL adds the
paper's camouflage) -> learning (Algorithm 1 / Algorithm 2) -> feedback ``u = -K xbar`` -> covert
attack from 5 s -> 10 s. The default model is the variant ``table`` (``A / 5``), whose LQR gain is
the paper's printed K table (docs/k_table_investigation.md); the full run also runs the printed
``A``. Theory: docs/theory.md, sections 6 (attacker, Lemma 1), 7 (camouflage) and 8 (detectors).
Writes ``results.json``, ``report.md`` and the figures into ``--out``; prints one PASS or FAIL line
and exits non-zero when an acceptance check fails.
"""
from __future__ import annotations

import dataclasses
import math
import pathlib
import sys

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _common import (Progress, check, detector_monte_carlo, make_parser, prepare_out, provenance, rel_fro, run,  # noqa: E402
                     keep_freed_memory, set_threads, write_json)
from _consensus_report import figures, write_report  # noqa: E402
from _lqr_ref import lqr_gain  # noqa: E402
from _report import yes_no  # noqa: E402

from arrl_torch import (ArrlError, SumOfSines, consensus_network, learn, lqr, paper_camouflage,  # noqa: E402
                        paper_gamma, rank_report)
from arrl_torch.attacks import simulate_covert_attack  # noqa: E402
from arrl_torch.identify import identify_ls, worst_case_model  # noqa: E402
from arrl_torch.pipeline import AttackOptions, EavesdropOptions, ExploreOptions, LearnOptions, run_timeline  # noqa: E402
from arrl_torch.signals import ATTACK_KINDS, AttackSignal  # noqa: E402
from arrl_torch.detect import noise_sigma  # noqa: E402
from arrl_torch.metrics import attack_cost, attacker_id_error, hidden_energy, residual_energy  # noqa: E402
from arrl_torch.subspace import identify_subspace  # noqa: E402
from arrl_torch.systems.consensus import PAPER_K_TABLE  # noqa: E402

PAPER_ATTACK_COST = 1.08e3      # Sec. VI-A: quadratic cost over 5-10 s under the covert attack (nominal)
NOISE_SWEEP = (1e-4, 1e-3, 1e-2, 1e-1)     # full run: measurement noise levels (relative to the state RMS)
NOISE_SWEEP_RUNS = 200
SWEEP_KEYS = ("sigma", "detection_rate", "median_detection_time", "false_alarm_rate", "cusum_detection_rate",
              "cusum_median_detection_time", "cusum_false_alarm_rate", "setpoint_detection_rate",
              "setpoint_median_detection_time", "setpoint_false_alarm_rate")
GAIN_RTOL = 1e-6                # acceptance: learned gains against lqr (quick mode's 10 substeps give ~1e-7)
TABLE_ATOL = 5e-5               # acceptance: half a unit of the printed table's 4th decimal
LEMMA1_RATIO = 1e-10            # acceptance: nominal residual / hidden energy (rounding level)
VISIBLE_RATIO = 1e-3            # acceptance: ARRL residual / hidden energy (the attack shows)


def parse_args(argv=None):
    p = make_parser(__doc__.splitlines()[0], default_out="results/consensus")
    p.add_argument("--variant", choices=("table", "printed"), default="table",
                   help="consensus model: 'table' = A/5 (reproduces the printed K table, default), 'printed' = A")
    p.add_argument("--attacker", choices=("ls", "worst_case"), default="ls",
                   help="attacker model: least-squares eavesdropper (default) or the paper's worst case "
                        "A~ = A - 2*0.3*1.02 I")
    p.add_argument("--attack", choices=ATTACK_KINDS, default="sines", help="attack signal (default sines)")
    p.add_argument("--amplitude", type=float, default=5.0, help="attack amplitude (default 5)")
    p.add_argument("--noise-level", type=float, default=1e-4,
                   help="measurement noise std relative to the RMS of the exploration states (default 1e-4)")
    p.add_argument("--false-alarm", type=float, default=1e-2,
                   help="false-alarm probability per run of each residual test (default 0.01)")
    return p.parse_args(argv)


def config_for(args) -> dict:
    quick = bool(args.quick)
    return dict(variant=args.variant, attacker=args.attacker, attack=args.attack, amplitude=args.amplitude,
                noise_level=args.noise_level, false_alarm=args.false_alarm, seed=args.seed, quick=quick,
                substeps=10 if quick else 40, feedback_substeps=2, n_calibration_runs=20 if quick else 400,
                n_test_runs=20 if quick else 400, probe=dict(kind="SumOfSines.random", n_sines=20,
                                                              band_rad_s=[1.0, 100.0], amplitude=1.0),
                noise_sweep=[] if quick else list(NOISE_SWEEP), noise_sweep_runs=NOISE_SWEEP_RUNS)


def detectors(tl, designer, K, cfg, *, dt, T_attack, T_end, seed):
    """The detector Monte Carlo of one design: noise ``noise_level`` x RMS of its exploration states,
    monitoring from the start of the closed loop, set-point band over the last second before the attack."""
    cl = tl.closed_loop
    return detector_monte_carlo(cl.t, cl.x_attack_free, cl.xbar, designer.A, designer.B, K, dt=dt,
                                sigma=noise_sigma(tl.exploration.x, cfg["noise_level"]),
                                window=(float(cl.t[0]), T_end), setpoint_window=(T_attack - 1.0, T_end),
                                T_attack=T_attack, false_alarm=cfg["false_alarm"],
                                n_calibration_runs=cfg["n_calibration_runs"], n_test_runs=cfg["n_test_runs"], seed=seed)


def design_metrics(tl, system, setup, designer, K, cfg, *, seed, T_attack, T_end, progress, label):
    A, B, Q, R = system.A, system.B, setup["Q"], setup["R"]
    cl = tl.closed_loop
    w = (T_attack, T_end)
    ls = identify_ls(tl.data, input="recorded")
    res = {"attacker_model": tl.attacker.kind,
           "attacker_id_error": float(attacker_id_error(tl.attacker.A, A)),
           "attacker_id_error_B": float(attacker_id_error(tl.attacker.B, B)),
           "ls_id_error": float(attacker_id_error(ls.A, A)), "ls_id_error_B": float(attacker_id_error(ls.B, B)),
           "designer_id_error": float(attacker_id_error(designer.A, A))}
    try:
        ss = identify_subspace(tl.exploration.x, tl.exploration.u, setup["dt"], input_hold="smooth")
        res["subspace_id_error"] = float(attacker_id_error(ss.A, A))
        res["subspace_id_error_B"] = float(attacker_id_error(ss.B, B))
        res["subspace_vs_ls"] = float(torch.linalg.matrix_norm(ss.A - ls.A) / torch.linalg.matrix_norm(A))
    except ArrlError as exc:           # e.g. MatrixLogarithmError on camouflaged data
        res["subspace_id_error"] = None
        res["subspace_error_message"] = str(exc)
    re = residual_energy(cl.t, cl.xbar, cl.xbar_attack_free, w)
    he = hidden_energy(cl.t, cl.x_tilde, w)
    cost = attack_cost(cl.t, cl.x, cl.u, Q, R, w)
    free_cost = attack_cost(cl.t, cl.x_attack_free, cl.u_attack_free, Q, R, w)
    # The loop is linear in zeta: cost(c * amplitude) = c0 + c1 c + c2 c^2, with c2 the attack part alone.
    c2 = attack_cost(cl.t, cl.x - cl.x_attack_free, cl.u - cl.u_attack_free, Q, R, w)
    c0, c1 = free_cost, cost - free_cost - c2
    disc = float(c1) ** 2 + 4 * float(c2) * (PAPER_ATTACK_COST - float(c0))
    scale = (-float(c1) + math.sqrt(disc)) / (2 * float(c2)) if disc >= 0 and float(c2) > 0 else math.nan
    res.update(residual_energy=float(re), hidden_energy=float(he), residual_to_hidden=float(re / he),
               attack_cost=float(cost), attack_free_cost=float(free_cost),
               amplitude_for_paper_cost=cfg["amplitude"] * scale)
    progress(f"  {label}: detectors ({cfg['n_calibration_runs']} calibration + {cfg['n_test_runs']} test runs)")
    det, traces = detectors(tl, designer, K, cfg, dt=setup["dt"], T_attack=T_attack, T_end=T_end, seed=seed)
    res.update(det)
    return res, traces


def noise_sweep(arrl, designer, cfg, *, dt, T_attack, T_end, seed) -> list:
    """The ARRL design's detectors at each noise level of ``cfg["noise_sweep"]``."""
    sweep = []
    for level in cfg["noise_sweep"]:
        c = dict(cfg, noise_level=level, n_calibration_runs=cfg["noise_sweep_runs"],
                 n_test_runs=cfg["noise_sweep_runs"])
        d, _ = detectors(arrl, designer, arrl.learned.K, c, dt=dt, T_attack=T_attack, T_end=T_end, seed=seed)
        sweep.append({"noise_level": level, **{k: d[k] for k in SWEEP_KEYS}})
    return sweep


def run_study(variant, cfg, progress):
    """One model variant: both designs through the timeline, learned gains, attack metrics, detectors.
    Returns ``(results, figure data)``."""
    system, setup = consensus_network(variant)
    A, B, Q, R, K0, x0 = system.A, system.B, setup["Q"], setup["R"], setup["K0"], setup["x0"]
    T_attack, T_end, dt = setup["T_attack"], setup["T_end"], setup["dt"]
    seed = cfg["seed"]
    K_model = lqr(A, B, Q, R).K
    K_control = torch.as_tensor(lqr_gain(A, B, Q, R, scipy=cfg["quick"]))   # --quick: control.lqr's SciPy route
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), amplitude=1.0, seed=seed)
    attack = AttackSignal(cfg["attack"], 6, amplitude=cfg["amplitude"], start=T_attack, seed=seed + 1)
    explore = ExploreOptions(probe=probe, dt=dt, n_samples=setup["n_samples"], substeps=cfg["substeps"])
    common = dict(attack=AttackOptions(signal=attack, T_end=T_end, substeps=cfg["feedback_substeps"]),
                  eavesdropping=EavesdropOptions(model=cfg["attacker"]))
    progress(f"[{variant}] nominal design: exploration ({cfg['substeps']} RK4 substeps), Algorithm 1, attack")
    nom = run_timeline(system, x0, explore, LearnOptions(Q=Q, R=R, K0=K0, algorithm="alg1"), **common)
    progress(f"[{variant}] ARRL design: camouflaged exploration, Algorithm 2, attack")
    cam = paper_camouflage(6)
    arrl = run_timeline(system, x0, dataclasses.replace(explore, camouflage=cam, gamma=paper_gamma()),
                        LearnOptions(Q=Q, R=R, K0=K0, algorithm="alg2"), **common)
    red = learn(arrl.data, Q, R, K0, algorithm="reduced", tol=1e-12)
    alg1_cam = learn(arrl.data, Q, R, K0, algorithm="alg1", tol=1e-12, check_stability=False)
    table = torch.tensor(PAPER_K_TABLE, dtype=A.dtype)
    K1, K2, Kr = nom.learned.K, arrl.learned.K, red.K
    out = {"variant": variant, "A": A, "B": B, "Q": Q, "R": R, "x0": x0, "K0": K0,
           "K_model_based": K_model, "K_alg1": K1, "K_alg2": K2, "K_reduced": Kr,
           "K_model_based_vs_python_control": float((K_model - K_control).abs().max()),
           "rel_error_alg1": rel_fro(K1, K_model), "rel_error_alg2": rel_fro(K2, K_model),
           "rel_error_reduced": rel_fro(Kr, K_model),
           "rel_error_alg1_on_camouflaged_data": rel_fro(alg1_cam.K, K_model),
           "paper_table_max_abs_dev": float((K1 - table).abs().max()),
           "paper_table_max_abs_dev_alg2": float((K2 - table).abs().max()),
           "paper_table_max_abs_dev_model_based": float((K_model - table).abs().max()),
           "iterations": {"alg1": nom.learned.iterations, "alg2": arrl.learned.iterations,
                          "reduced": red.iterations},
           "converged": {"alg1": nom.learned.converged, "alg2": arrl.learned.converged, "reduced": red.converged},
           "eig_A": torch.linalg.eigvals(A).real.sort().values,
           "eig_closed_loop": torch.linalg.eigvals(A - B @ K_model).real.sort().values,
           "rank_report": {"nominal": rank_report(nom.data), "arrl": rank_report(arrl.data)}}
    designers = {"nominal": identify_ls(nom.data, input="total"), "arrl": identify_ls(arrl.data, input="total")}
    traces = {}
    timing = dict(seed=seed, T_attack=T_attack, T_end=T_end, progress=progress)
    for label, tl in (("nominal", nom), ("arrl", arrl)):
        out[label], traces[label] = design_metrics(tl, system, setup, designers[label], tl.learned.K, cfg,
                                                   label=f"[{variant}] {label}", **timing)
    if not cfg["quick"]:
        alt = "worst_case" if cfg["attacker"] == "ls" else "ls"
        progress(f"[{variant}] ARRL design against the {alt} attacker model")
        model = (worst_case_model(A, B, cam, eps_sc=2.0) if alt == "worst_case"
                 else identify_ls(arrl.data, input="recorded"))
        cl = simulate_covert_attack(system, arrl.exploration.x[..., -1, :], arrl.learned.K, model.A, model.B, attack,
                                    t_start=float(arrl.exploration.t[-1]), T_end=T_end, dt=dt,
                                    substeps=cfg["feedback_substeps"])
        tl_alt = dataclasses.replace(arrl, attacker=model, closed_loop=cl)
        out[f"arrl_{alt}"], _ = design_metrics(tl_alt, system, setup, designers["arrl"], arrl.learned.K, cfg,
                                               label=f"[{variant}] arrl_{alt}", **timing)
        progress(f"[{variant}] noise sweep of the residual detector (ARRL design)")
        out["arrl"]["noise_sweep"] = noise_sweep(arrl, designers["arrl"], cfg, dt=dt, T_attack=T_attack, T_end=T_end,
                                                 seed=seed)
    return out, dict(timelines={"nominal": nom, "arrl": arrl}, K_model=K_model, traces=traces, T_attack=T_attack)


def acceptance(r: dict) -> dict:
    """The study's acceptance checks (the claims of its report)."""
    n_, a_ = r["nominal"], r["arrl"]
    worst = max(("rel_error_alg1", "rel_error_alg2", "rel_error_reduced"), key=lambda k: r[k])
    checks = {"learned_gains_exact": check(r[worst] < GAIN_RTOL, f"largest learned-gain error {worst} = "
                                           f"{r[worst]:.2e}, required < {GAIN_RTOL:g}")}
    if r["variant"] == "table":
        checks["paper_table_reproduced"] = check(
            r["paper_table_max_abs_dev"] < TABLE_ATOL, f"max abs deviation of K_alg1 from the printed table "
            f"{r['paper_table_max_abs_dev']:.3g}, required < {TABLE_ATOL:g} (4-decimal rounding)")
    checks["lemma1_nominal_covert"] = check(n_["residual_to_hidden"] < LEMMA1_RATIO, f"nominal residual / hidden "
                                            f"energy {n_['residual_to_hidden']:.2e}, required < {LEMMA1_RATIO:g}")
    checks["arrl_attack_visible"] = check(a_["residual_to_hidden"] > VISIBLE_RATIO, f"ARRL residual / hidden energy "
                                          f"{a_['residual_to_hidden']:.3g}, required > {VISIBLE_RATIO:g}")
    checks["detector_flags_arrl_only"] = check(a_["detected"] and not n_["detected"], "chi-square test on draw 0 "
                                               f"detects the ARRL attack: {yes_no(a_['detected'])}, the nominal one: "
                                               f"{yes_no(n_['detected'])}; required yes / no")
    return checks


def main(argv=None):
    args = parse_args(argv)
    set_threads(args.threads)
    keep_freed_memory()
    progress = Progress()
    cfg = config_for(args)
    out = prepare_out(args.out)
    results, fig_data = run_study(args.variant, cfg, progress)
    results["config"] = cfg
    progress(f"[{args.variant}] figures")
    captions = figures(out, fig_data)
    results["figures"] = list(captions)
    if not cfg["quick"]:
        other = "printed" if args.variant == "table" else "table"
        results["variants"] = {other: run_study(other, cfg, progress)[0]}
    results["acceptance_checks"] = acceptance(results)
    results["runtime_s"] = progress.elapsed()
    write_report(out / "report.md", results, cfg, captions)
    results["provenance"] = provenance()
    write_json(out / "results.json", results)
    progress(f"wrote {out / 'results.json'}, {out / 'report.md'} and {len(captions)} figures")
    n_, a_ = results["nominal"], results["arrl"]
    print(f"rel errors: alg1 {results['rel_error_alg1']:.2e}, alg2 {results['rel_error_alg2']:.2e}, "
          f"reduced {results['rel_error_reduced']:.2e}; paper table dev {results['paper_table_max_abs_dev']:.2e}")
    print(f"Lemma 1: nominal residual/hidden {n_['residual_to_hidden']:.2e}; ARRL residual energy "
          f"{a_['residual_energy']:.3g}; detected: nominal {yes_no(n_['detected'])}, ARRL {yes_no(a_['detected'])} "
          f"(after {a_['detection_time']:.3g} s)")
    return results


if __name__ == "__main__":
    run(main, "consensus")
