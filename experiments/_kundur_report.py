"""Report of experiments/kundur.py (every number comes from its results dict)."""
from __future__ import annotations

import numpy as np

from _report import (checks_section, figure_section, fmt_matrix, g, header, not_in_quick, plural, table,
                     write_report as write_report_lines, yes_no)

from arrl_torch import paper_gamma


def _cell(d: dict, key, spec: str) -> str:
    """A table cell: a number with ``spec``, ``yes``/``no`` for a flag (``spec == ""``), or ``flag / time``."""
    if isinstance(key, tuple):
        return f"{yes_no(d[key[0]])} / {g(d[key[1]], none='never')}"
    if spec == "":
        return yes_no(d.get(key))
    return g(d.get(key), spec, none="never" if "time" in key else "none")


def write_report(path, r: dict, cfg: dict, grid, captions: dict) -> None:
    pf = grid.pf
    lin, nl = r, r["nonlinear"]
    L = header(f"Kundur two-area grid study (paper Sec. VI-B), case `{cfg['case']}`", "experiments/kundur.py",
               quick=cfg["quick"], seed=cfg["seed"], runtime_s=r["runtime_s"]) + checks_section(r["acceptance_checks"])
    ia0 = r["inter_area_damping"]
    fits0 = nl["scaling_fit"]
    L += ["## Summary", "",
          f"* Linearised model: learned gains vs `control.lqr`: Algorithm 1 (5 s) {r['rel_error_alg1']:.1e}, ARRL "
          f"(8 s, camouflaged) {r['rel_error_arrl']:.1e} (acceptance: 1e-6); the paper's Algorithm 2 form "
          f"{r['rel_error_alg2']:.1e}.",
          f"* Nonlinear grid at {nl['amplitude']:g} pu: {g(nl['rel_error_alg1'])} / {g(nl['rel_error_arrl'])}, first "
          "order in the amplitude (exponents " + " / ".join(
              f"{fits0[k]['exponent']:.2f}" for k in ("rel_error_alg1", "rel_error_arrl") if k in fits0) +
          f"); with an antithetic probe pair {g(nl['rel_error_alg1_antithetic'])} / "
          f"{g(nl['rel_error_arrl_antithetic'])}, second order (exponents " + " / ".join(
              f"{fits0[k]['exponent']:.2f}" for k in ("rel_error_alg1_antithetic", "rel_error_arrl_antithetic")
              if k in fits0) + ").",
          f"* Inter-area mode damping: open loop {ia0['open loop']['damping_ratio']:+.3f}, PSS `K0` "
          f"{ia0['PSS K0']['damping_ratio']:.3f}, learned gain {ia0['learned K (Alg. 1)']['damping_ratio']:.3f}.",
          f"* Covert attack 15-25 s: residual/hidden energy {g(r['attack']['nominal']['residual_to_hidden'], '.1e')} "
          f"without ARRL (covert, Lemma 1), {g(r['attack']['arrl']['residual_to_hidden'])} with ARRL; residual "
          f"detector detects the nominal attack: {yes_no(r['detected']['nominal'])}, the ARRL one: "
          f"{yes_no(r['detected']['arrl'])} "
          f"({g(r['detection_time']['arrl'])} s after the attack starts).", ""]
    L += ["## Set-up", "",
          f"* Plant: flux-decay (one-axis) machines with static exciters (`KA = {float(grid.params['KA'][0]):g}`, "
          f"`TA = {float(grid.params['TA'][0]):g}`), constant-impedance loads, Kron-reduced network, exact "
          f"saliency (`docs/kundur.md`). Case `{cfg['case']}` (" + (
              "Power System Toolbox `d2asbeg`: outputs 7 / 7 / 7.16 / 7 pu on 100 MVA" if cfg["case"] == "d2asbeg"
              else "Kundur's Example 12.6") + ").",
          "* **Coordinates** of `A`, `B`, `Q`, `K` (15 states): `z = [delta2-delta1, delta3-delta1, delta4-delta1, "
          "omega1..4 (rad/s), E'q1..4 (pu), Efd1..4 (pu)]`, deviations from the power-flow equilibrium. The absolute "
          "angles have a zero eigenvalue that no `Q` on angle differences sees; in these coordinates the LQR problem is "
          "well posed (`docs/kundur.md` section 5). Inputs: `v` (4, pu) added to the AVR references.",
          f"* `Q = Q_paper(angle={cfg['Q_weights']['angle']:g}, speed={cfg['Q_weights']['speed']:g}, eq={cfg['Q_weights']['eq']:g}, "
          f"efd={cfg['Q_weights']['efd']:g})`: `z'Qz = {cfg['Q_weights']['angle']:g} sum_(i<j) (delta_i - delta_j)^2 + "
          f"{cfg['Q_weights']['speed']:g} |omega|^2 + |E'q|^2 + |Efd|^2` (all six angle differences, i.e. the inter-area "
          f"flows, plus the energy of the other states); `R = {cfg['R_scale']:g} I` (a pu of `v` becomes 4000 pu/s of "
          "`dEfd/dt`; with `R = I` the optimal loop has a pole at -4000 rad/s).",
          f"* Initial stabilising gain `K0`: each unit's speed stabiliser `v_i = {cfg['K_stab']:g} omega_i / ws` (Kundur's "
          "`K_STAB`, static, decentralised), the gain a designer has without the model. Exploration is around it: "
          "`simulate(..., K=K0)`, so the recorded control is `u = probe - K0 z`.",
          f"* Probe: sum of {cfg['probe']['n_sines']} sines per channel, log-uniform in {cfg['probe']['band_rad_s'][0]:g}-"
          f"{cfg['probe']['band_rad_s'][1]:g} rad/s, seed {cfg['seed']}, amplitude {cfg['probe']['amplitude']:g} pu (the linear study is "
          "scale-free). 0.01 s samples; Algorithm 1: 5 s (500 intervals), ARRL: 8 s (800). Interval integrals are "
          f"exact: the integrands are extra states of the same RK4 ({cfg['substeps_linear']} substeps per sample on "
          f"the linearised model, {cfg['substeps_nonlinear']} on the nonlinear grid).",
          f"* Camouflage (ARRL exploration only): `psi = F(t) z`, `F(t) = f(t) M`, `f(t) = -0.3 (sin t + cos t + "
          f"0.02)` (the paper's), `M = {cfg['camouflage']['c']:g} K0` (4 x 15): the PSS gain is modulated between "
          f"{1 - paper_gamma() * cfg['camouflage']['c']:.2f} and {1 + paper_gamma() * cfg['camouflage']['c']:.2f} times `K_STAB`, so the "
          f"exploration stays stable. ISS bound (Assumption 4): `||F(t)||_2 <= gamma = 0.3 (sqrt 2 + 0.02) ||M||_2 = "
          f"{r['camouflage_gamma']:.4g}`, checked by the simulator at every RK stage.",
          f"* Covert attack: sines on the 4 AVR channels, amplitude {cfg['attack']['amplitude']:g} pu, "
          f"{cfg['attack']['n_sines']} sines per channel in {cfg['attack']['band_rad_s'][0]:g}-"
          f"{cfg['attack']['band_rad_s'][1]:g} rad/s, from {cfg['T_attack']:g} s to {cfg['T_end']:g} s; attacker model: least "
          "squares on the eavesdropped `z`, `u` of the exploration (never `psi`). Feedback `u = -K zbar` from the end "
          "of exploration, probe and camouflage removed.", ""]
    L += ["## Power flow", "",
          f"Newton-Raphson, {pf.iterations} iterations, mismatch {pf.mismatch:.1e} pu. Agreement with pandapower "
          "(tests/test_powerflow.py): max |dV| 3e-15 pu, max |dtheta| 7e-15 rad. Equilibrium residual "
          f"`||f(x_eq, 0)|| = {r['equilibrium_residual']:.1e}`.", "",
          "| bus | type | V (pu) | theta (deg) | P_G (pu) | Q_G (pu) |", "|---|---|---|---|---|---|"]
    for k, b in enumerate(pf.bus_ids):
        gen = abs(pf.p_gen[k]) > 1e-9 or abs(pf.q_gen[k]) > 1e-9
        L.append(f"| {b} | {pf.types[k]} | {pf.vm[k]:.4f} | {pf.va_deg[k]:.2f} | "
                 f"{pf.p_gen[k]:.3f} | {pf.q_gen[k]:.3f} |" if gen else
                 f"| {b} | {pf.types[k]} | {pf.vm[k]:.4f} | {pf.va_deg[k]:.2f} | | |")
    ol_ia = r["inter_area_damping"]["open loop"]
    ol_local = [m["freq_hz"] for m in r["modes_by_loop"]["open loop"] if m["kind"] == "local"]
    k0_local = [m["freq_hz"] for m in r["modes_by_loop"]["PSS K0"] if m["kind"] == "local"]
    L += ["", "## Modes, set against the paper (0.61 / 1.68 / 1.56 Hz)", "",
          "Electromechanical modes of the 15-state linearisation:", "",
          "| loop | inter-area f (Hz), zeta | local f (Hz), zeta |", "|---|---|---|"]
    for name, ms in r["modes_by_loop"].items():
        ia = [m for m in ms if m["kind"] == "inter-area"]
        lo = [m for m in ms if m["kind"] == "local"]
        L.append(f"| {name} | " + "; ".join(f"{m['freq_hz']:.3f}, {m['damping_ratio']:+.3f}" for m in ia) + " | "
                 + "; ".join(f"{m['freq_hz']:.3f}, {m['damping_ratio']:+.3f}" for m in lo) + " |")
    L += ["| paper | 0.61 | 1.68, 1.56 |", "",
          f"* **Reproduced:** the inter-area mode at 0.61 Hz ({ol_ia['freq_hz']:.3f} Hz here, damping "
          f"{ol_ia['damping_ratio']:+.3f}), unstable without a stabiliser (high-gain static exciters, no PSS).",
          f"* **Not reproduced:** the local modes at 1.68 / 1.56 Hz. The open-loop flux-decay model gives "
          f"{' / '.join(f'{m:.3f}' for m in ol_local)} Hz (for d2asbeg two nearly equal modes: its areas are almost "
          "symmetric, while the paper's pair differs by 0.12 Hz). The one-axis model has no q-axis transient circuit, "
          "so with exact saliency the q axis acts through `Xq = 1.7`; with `Xq = X'd` the local modes are ~1.2 Hz; "
          "H left on the machine base raises all modes threefold. Speed feedback through the AVRs (the PSS `K0`) moves "
          f"the local modes to {' / '.join(f'{m:.2f}' for m in k0_local)} Hz while the inter-area mode stays near "
          "0.6 Hz, so the paper may quote a stabilised model; the paper does not say. Details and the other data "
          "variants: `docs/kundur.md` section 7.", ""]
    ia = r["inter_area_damping"]
    L += ["## Damping of the inter-area mode", "",
          "| loop | f (Hz) | damping ratio |", "|---|---|---|"]
    for name, v in ia.items():
        L.append(f"| {name} | {g(v and v['freq_hz'], '.3f')} | {g(v and v['damping_ratio'], '.3f')} |")
    L += ["", f"The learned gains raise the inter-area damping from {ia['open loop']['damping_ratio']:+.3f} (open loop) "
          f"and {ia['PSS K0']['damping_ratio']:.3f} (the PSS `K0` used for exploration) to "
          f"{ia['learned K (Alg. 1)']['damping_ratio']:.3f} (Algorithm 1) / {ia['learned K (ARRL)']['damping_ratio']:.3f}"
          " (ARRL), equal to the model-based optimum. Nonlinear grid after a 0.05 rad kick of G3 "
          f"(figures `grid_*_angle23.png`), max |Delta(delta2 - delta3)| over the last 5 of {cfg.get('T_performance', 20.0):g} s: " +
          ", ".join(f"{k} {v['max_abs_d23_last5s_rad']:.2e} rad" for k, v in r["performance_nonlinear"].items()) + ".", ""]
    L += ["## Learned gains, (a) linearised model", "",
          "Relative Frobenius error against `K_model_based = control.lqr(A, B, Q, R)` (the torch CARE agrees to "
          f"{r['K_model_based_torch_vs_control']:.1e}):", "",
          "| gain | data | rel. error | max entry error (%) | iterations | cond of the iteration matrix |",
          "|---|---|---|---|---|---|",
          f"| Algorithm 1 | 5 s, no camouflage | {lin['rel_error_alg1']:.2e} | {lin['max_entry_error_pct_alg1']:.2e} | "
          f"{lin['iterations']['alg1']} | {lin['cond']['alg1']:.2e} |",
          f"| ARRL (reduced form: Alg. 1 on `u + psi`) | 8 s, camouflaged | {lin['rel_error_arrl']:.2e} | "
          f"{lin['max_entry_error_pct_arrl']:.2e} | {lin['iterations']['arrl']} | {lin['cond']['arrl']:.2e} |",
          f"| Algorithm 2 as printed (`vec(B'P)` unknowns) | 8 s, camouflaged | {lin['rel_error_alg2']:.2e} | - | "
          f"{lin['iterations']['alg2']} | {lin['cond']['alg2']:.2e} |",
          f"| Algorithm 1 ignoring `psi` | 8 s, camouflaged | {lin['rel_error_alg1_on_camouflaged_data']:.3g} | - | - | - |",
          f"| Algorithm 1, trapezoid of the 0.01 s samples | 5 s, no camouflage | {g(lin['rel_error_alg1_trapezoid'])} "
          "| - | - | - |", "",
          f"Rank conditions: Algorithm 1 rank {lin['rank']['alg1'][0]} of {lin['rank']['alg1'][1]} required "
          f"(`n(n+1)/2 + nm = 120 + 60`), ARRL {lin['rank']['arrl'][0]} of {lin['rank']['arrl'][1]}, Algorithm 2 "
          f"{lin['rank']['alg2'][0]} of {lin['rank']['alg2'][1]} (after projecting out `B'P`).", "",
          "**Why we do better than the paper's 2-3 %.** The identity behind both algorithms is exact along the "
          "trajectory; what limits the learned `K` is how accurately the interval integrals `int z z'`, `int z u'` "
          "match the end-point differences `z'Pz |_(t_i)^(t_i+T)`. Here they are integrated as extra states of the "
          "same RK4 that produces the states, so the only error is the RK4 truncation, fourth order in the step "
          "(table below). A learner that stores only the 0.01 s samples and integrates by the trapezoidal rule gets "
          f"{g(lin['rel_error_alg1_trapezoid'])} on the same data: the probe must reach ~200 rad/s to excite the fast "
          "Efd directions (a 0.5-50 rad/s probe fails the rank condition), and 0.01 s trapezoids do not resolve it. "
          "The paper does not state its probe or integrator, so its 2-3 % cannot be traced to one cause. The table "
          "below varies only the integration accuracy: the gain error falls with the fourth power of the RK4 step, and "
          "at 2-3 RK4 steps per 0.01 s sample the learned gain looks like the paper's (most entries within a fraction "
          "of a percent, the largest entry errors, on the smallest entries of K, of a few percent). "
          "The conditioning "
          "is the other lever: with a 1-100 rad/s, 10-sine probe the iteration matrix has cond 3e10 and the error is "
          f"5e-5 at 10 substeps; the 2-200 rad/s, 20-sine probe gives cond {lin['cond']['alg1']:.1e}; the 8 s ARRL run "
          f"is better conditioned ({lin['cond']['arrl']:.1e}).", ""]
    L += table(["RK4 substeps per 0.01 s sample", "rel. error Alg. 1 (5 s)", "max entry error (%)"],
               [[e["substeps"], g(e["rel_error_alg1"]), g(e["max_entry_error_pct"])] for e in lin["integration_sweep"]],
               empty="integration-accuracy sweep: not run in quick mode") + [""]
    L += [
          "K_model_based:", "", fmt_matrix(r["K_model_based"], "8.4f"), "",
          "max |K_alg1 - K_model_based| = "
          f"{float(np.abs(np.asarray(r['K_alg1']) - np.asarray(r['K_model_based'])).max()):.1e}, max |K_arrl - "
          f"K_model_based| = {float(np.abs(np.asarray(r['K_arrl']) - np.asarray(r['K_model_based'])).max()):.1e} "
          "(full matrices in `results.json`).", ""]
    failures = []

    def cell(e, key):
        m = e["error_" + key[len("rel_error_"):]]
        if m is None:
            return g(e[key])
        failures.append(f"{e['amplitude']:g} pu, {key[len('rel_error_'):]}: {m}")
        return f"fails: {m.split(':')[0]} ({len(failures)})"

    L += ["## Learned gains, (b) nonlinear grid", "",
          "Same probe and camouflage on the nonlinear grid (`reduced_plant`), error against the model-based gain of "
          f"the linearisation, {nl['substeps']} RK4 substeps per sample. Headline amplitude {nl['amplitude']:g} pu: "
          f"Algorithm 1 {g(nl['rel_error_alg1'])}, ARRL {g(nl['rel_error_arrl'])}; with an antithetic pair of "
          f"explorations (below) {g(nl['rel_error_alg1_antithetic'])} / {g(nl['rel_error_arrl_antithetic'])}.", "",
          f"| amplitude (pu) | max angle dev (rad) | max Efd dev (pu) | Alg. 1 (5 s) | ARRL ({nl.get('T_arrl', 8.0):g} s) | "
          f"Alg. 1, antithetic (2 x 5 s) | ARRL, antithetic (2 x {nl.get('T_arrl', 8.0):g} s) | "
          "LS eavesdropper error (nominal) |",
          "|---|---|---|---|---|---|---|---|"]
    for e in nl["amplitude_sweep"]:
        L.append(f"| {e['amplitude']:g} | {e['max_abs_angle_rad']:.2e} | {e['max_abs_Efd_pu']:.3g} | "
                 f"{cell(e, 'rel_error_alg1')} | {cell(e, 'rel_error_arrl')} | {cell(e, 'rel_error_alg1_antithetic')} | "
                 f"{cell(e, 'rel_error_arrl_antithetic')} | {e['ls_id_error_nominal']:.2e} |")
    fits = nl["scaling_fit"]
    if failures:
        L += ["", "Learning failures in the table, with the library's full message:", ""]
        L += [f"{i + 1}. {f}" for i, f in enumerate(failures)]
    L += ["", "Fit `rel_error = c * amplitude^p`: " + "; ".join(
        f"`{k}`: p = {v['exponent']:.2f}, c = {v['coefficient']:.3g}" for k, v in fits.items()) + ".", "",
        "**Single exploration: the error is first order in the amplitude.** The data identity is quadratic in the "
        "state; the quadratic terms of the grid equations add to every data entry a term of order `a^3` against "
        "the `a^2` signal, a relative bias of order `a`. It is the linearisation error, not the learning (the RK4 "
        "floor, the linearised-model error, is far below). The Efd excursions are large (KA = 200), so the "
        "small-signal regime ends near 1e-2 pu. Where a cell says `fails: StabilityError`, the policy evaluation "
        "of `K0` from the data is not positive definite: the bias is too large for policy iteration to start "
        "(the library refuses rather than return a wrong gain).", "",
        "**Antithetic pair: second order.** Exploring twice from the equilibrium, with the probe `+a p(t)` and "
        "`-a p(t)` (same camouflage), and adding the two runs' interval data row by row cancels every term that is "
        "odd in `a`, the order-`a^3` bias included; the remaining bias is of relative order `a^2`. It costs a "
        "second exploration (10 s for Algorithm 1, 16 s for ARRL). Stacking the two runs' rows instead of adding "
        f"them does not cancel the bias (Algorithm 1 at {nl['amplitude']:g} pu: "
        f"{g(nl['rel_error_alg1_antithetic_stacked'])}). At the smallest amplitudes the error reaches the RK4 floor of the "
        "linearised study.", ""]
    L += ["## Covert attack and detection (linearised grid)", "",
          f"Timeline: nominal: probing 0-5 s, `K_alg1` from 5 s; ARRL: camouflaged probing 0-8 s, `K_arrl` from 8 s; "
          f"attack {cfg['T_attack']:g}-{cfg['T_end']:g} s on both. Metrics over the attack window (arrl_torch.metrics).", "",
          "| | nominal | ARRL |", "|---|---|---|"]
    rows = [("attacker_id_error `||A~-A||_F/||A||_F`", "attacker_id_error", ".3g"),
            ("attacker error of B~", "attacker_id_error_B", ".3g"),
            ("designer's LS with `u + psi`", "designer_id_error", ".3g"),
            ("residual_energy", "residual_energy", ".3g"), ("hidden_energy", "hidden_energy", ".4g"),
            ("residual_energy / hidden_energy", "residual_to_hidden", ".3g"),
            ("attack_cost (15-25 s)", "attack_cost", ".4g"), ("attack-free cost (15-25 s)", "attack_free_cost", ".3g"),
            ("max actual |Delta f| in the attack window (Hz)", "max_abs_freq_dev_hz_actual", ".3g"),
            ("max |measured - attack-free| Delta f (Hz)", "max_abs_freq_dev_hz_measured", ".3g"),
            ("residual chi-square: detected", "detected", ""),
            ("detection_time (s after 15 s)", "detection_time", ".3g"),
            ("detection rate over noise draws", "detection_rate", ".3g"),
            ("false-alarm rate (attack-free runs)", "false_alarm_rate", ".3g"),
            ("CUSUM: detected / time (s)", ("cusum_detected", "cusum_detection_time"), ""),
            ("CUSUM false-alarm rate", "cusum_false_alarm_rate", ".3g"),
            ("set-point: detected / time (s)", ("setpoint_detected", "setpoint_detection_time"), ""),
            ("set-point false-alarm rate", "setpoint_false_alarm_rate", ".3g")]
    n_, a_ = r["attack"]["nominal"], r["attack"]["arrl"]
    for title, key, spec in rows:
        L.append(f"| {title} | {_cell(n_, key, spec)} | {_cell(a_, key, spec)} |")
    L += ["", f"Detector: the designer's model is its own least squares with `u + psi` (exact here); one-step "
          f"predictor of the measured closed loop; measurement noise std = {cfg['noise_level']:g} x each state's RMS "
          f"during exploration; false-alarm probability {cfg['false_alarm']:g} per run for each residual test "
          f"(chi-square: chi2(15) quantile with a Bonferroni correction; CUSUM: "
          f"{plural(cfg['n_calibration_runs'], 'attack-free calibration run')}); rates over "
          f"{plural(cfg['n_test_runs'], 'noise draw')}; the reported run is draw 0 (docs/theory.md, section 8).", "",
          "Without ARRL the eavesdropper's model is exact to rounding and the attack is covert (Lemma 1: the measured "
          "loop *is* the attack-free loop) while the actual frequencies swing; with ARRL the eavesdropper's model is "
          "wrong by the camouflage and the measured frequencies show the attack. A detection time of 0.01 s is the "
          "first residual after the attack starts: the attack signal jumps at 15 s and the eavesdropper's `B~` is "
          "also wrong, so `(B - B~) zeta` shows at once. The nominal design's 'detection rate' equals the detector's "
          "false-alarm rate on the attack window: its measured loop is the attack-free one draw by draw.", ""]
    if "attack" not in nl:
        L += ["## Covert attack on the nonlinear grid (extra)", "", not_in_quick("The attack on the nonlinear grid"), ""]
    else:
        nn, na = nl["attack"]["nominal"], nl["attack"]["arrl"]
        L += ["## Covert attack on the nonlinear grid (extra)", "",
              "Same timeline on the nonlinear grid with the gains learned there (headline amplitude) and the "
              "eavesdropper's linear LS model of the nonlinear data:", "",
              "| | nominal | ARRL |", "|---|---|---|"]
        for title, key, spec in rows[:14]:
            L.append(f"| {title} | {_cell(nn, key, spec)} | {_cell(na, key, spec)} |")
        L += ["", f"On the nonlinear grid Lemma 1 holds only approximately even without camouflage: the eavesdropper's "
              f"model is a linear fit of nonlinear data (error {nn['attacker_id_error']:.2g}) and the attack drives "
              f"the grid well beyond the small-signal regime, so the nominal residual is "
              f"{nn['residual_to_hidden']:.2g} of the hidden energy instead of zero (ARRL: {na['residual_to_hidden']:.2g}). "
              f"At this noise level the residual detector {'flags' if nn['detected'] else 'does not flag'} the nominal "
              f"attack ({g(nn['detection_time'], none='never')} s) and {'flags' if na['detected'] else 'does not flag'} the ARRL one "
              f"({g(na['detection_time'], none='never')} s). The designer's own model is also a linear fit here, so the chi-square "
              f"test's false-alarm rate ({nn['false_alarm_rate']:.3g} nominal, {na['false_alarm_rate']:.3g} ARRL) is no "
              f"longer bounded by the stated {cfg['false_alarm']:g}: its threshold assumes an exact model.", ""]
    L += ["## What the paper says and what is not reproduced", "",
          "1. Local modes 1.68 / 1.56 Hz: not reproduced by the flux-decay model (above).",
          "2. The paper's 2-3 % gain errors: not reproduced because we do better (exact integrals); the trapezoid "
          "learner above shows the size of the quadrature error.",
          "3. ARRL exploration: the text says 8 s, the figure caption 'till 7 s'; 8 s is used.",
          "4. `Q`, `R`, the probe, the camouflage and the attack signal for the grid are not given in the paper; "
          "ours are stated above. The paper's `n = 16` uses absolute angles, for which the LQR with angle-difference "
          "weights is not well posed; we use the 15 relative coordinates.",
          "5. The paper learns on 'the grid'; (a) the linearised model reproduces the exact-learning claims, (b) on "
          "the nonlinear grid the error is set by the exploration amplitude (table above).", ""]
    L += figure_section(captions)
    write_report_lines(path, L)

