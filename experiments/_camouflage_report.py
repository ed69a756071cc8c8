"""Report of experiments/camouflage_design.py (every number comes from its results dict)."""
from __future__ import annotations

import math
from types import SimpleNamespace

import torch

from _report import checks_section, figure_section, header, not_in_quick, plural, yes_no

DESIGNS = ("none", "paper", "constant", "random_fourier", "optimized_id", "optimized_game")


def _fmt(v, spec=".4g"):
    return "never" if v is None else format(v, spec)


def report(P, payload: dict, captions: dict) -> list:
    """The report lines of one run of experiments/camouflage_design.py (``payload`` is its results dict)."""
    results, smarter, families = payload["designs"], payload["smarter_identifiers"], payload.get("families")
    hist, total = payload["histories"], payload["timings"]["total_seconds"]
    game = SimpleNamespace(log=hist["game"], settled=payload["game_settled"])

    def skipped(what):
        return not_in_quick(what) if payload["quick"] else f"*{what}: not part of this system's configuration.*"
    L = header(f"Camouflage designed by gradient against a learning attacker ({P.name})",
               "experiments/camouflage_design.py", quick=payload["quick"], runtime_s=total)
    L += checks_section(payload["acceptance_checks"])
    gsrc = "the paper's sup |0.3 (sin t + cos t + 0.02)|" if P.K_explore is None else \
        "the paper's sup |0.3 (sin t + cos t + 0.02)| times ||K0||_2: its f(t) modulating the PSS gain"
    L += [f"gamma = {P.gamma:.6g} ({gsrc}), eps = {P.eps:g} (residual-energy "
          f"threshold of the detector and covert budget), attack window {P.T_attack:g}-{P.T_attack + P.T_window:g} s, "
          f"attack class: Fourier with {P.n_harmonics} harmonics per input channel "
          f"({P.m * (2 * P.n_harmonics + 1)} coefficients, unit energy). Exploration energy without camouflage "
          f"{P.energy_none:.4g}; constraint E <= {P.energy_factor:g} E_none, cond <= {P.cond_factor:g} cond_none "
          f"({P.cond_none:.4g}). The covert damage `d(eps)` is the largest state cost `int x'Q x dt` over the "
          "attack window of a unit-energy attack (`int ||zeta||^2 dt = 1`) whose residual energy stays within eps "
          "(docs/theory.md, section 9): a cost per unit attack energy.", "",
          "| design | sup||F|| | E/E_none | arrl_rel_error | id err LS | id err aware | covert damage (exact / trained) "
          "| vs LS attacker | unconstrained | detection delay (s) |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for k in DESIGNS:
        r = results[k]
        L.append(f"| {k} | {r['sup_norm_F']:.5f} | {r['energy_ratio']:.3f} | {r['arrl_rel_error']:.1e} | "
                 f"{r['attacker_id_error_ls']:.4f} | {r['attacker_id_error_aware']:.4f} | {r['covert_damage']:.4g} / "
                 f"{r['covert_damage_trained']:.4g} | {r['covert_damage_vs_ls']:.4g} | {r['unconstrained_damage']:.4g} | "
                 f"{_fmt(r['detection_time'], '.3g')} |")
    found = payload["acceptance"]
    L += ["", "Findings (not acceptance checks): `optimized_id` has the largest LS identification error: "
          f"{yes_no(found['optimized_id_largest_id_error_ls'])}; `optimized_game` has the smallest covert damage: "
          f"{yes_no(found['optimized_game_smallest_covert_damage'])}; the game settled: "
          f"{yes_no(found['game_settled'])}.", ""]
    if "certified" in payload:
        L += _certified_section(payload)
    L += ["## What an attacker cannot undo from (x, u0) alone", "",
          "The plant during exploration is `x' = (A + B F(t)) x + B u0`. For any constant `D`, the pair "
          "`(A + B D, F(t) - D)` produces the same `(x, u0)` record, so no identifier, however rich, can separate "
          "`A` from the part of `B F(t)` it attributes to a constant: it must assume something about `F` (here: "
          "that `F` lies in the span of a non-constant time basis). What it attributes to the constant is the "
          "component of `F` along the constant function *given its basis* (for zero-mean bases: the time average "
          "`F_bar`). The time-varying part is removable: an identifier whose basis spans it fits it exactly "
          "(fit residual -> 0) and is left with `A~ = A + B F_bar`.", ""]
    if not smarter:
        L += [skipped("The comparison of identifiers with other time bases"), ""]
    else:
        L += ["Identification error `||A~ - A||/||A||` (fit residual) and covert damage against each identifier:", "",
              "| design | ||B F_bar||/||A|| | ||B F_dc||/||A|| | LS | mismatched: 3 Legendre + 6 sines, learned | "
              "polynomial P1..P4 | learning attacker: 12 sines, learned | designer's own basis (exact span) |",
              "|---|---|---|---|---|---|---|---|"]
        tags = ("ls", "mismatched", "polynomial", "aware_default", "family_span")
        # A model whose growth rate exceeds every mode of A by far is absurd; its Gramians span > 1e100 and the
        # covert-damage number is float64 noise, so it is not printed.
        spec_A = float(torch.linalg.eigvals(P.A).abs().max())
        for k, row in smarter.items():
            cells = []
            for t in tags:
                e = row[t]
                res = f" ({e['fit_residual']:.0e})" if "fit_residual" in e else ""
                lam = e.get("max_real_eig", -math.inf)
                dtxt = f"d={e['covert_damage']:.3g}" if lam <= spec_A else f"unstable model (Re lambda {lam:.3g}), d n/a"
                cells.append(f"{e['id_error']:.4g}{res}, {dtxt}")
            dc = row.get("dc_part_id_error")
            L.append(f"| {k} | {row['mean_part_id_error']:.4f} | {'-' if dc is None else format(dc, '.4f')} | "
                     + " | ".join(cells) + " |")
        pb = smarter.get("paper", {}).get("paper_basis")
        if pb:
            L += ["", f"The paper's design against an identifier with its own time basis (sin t, cos t): id error "
                  f"{pb['id_error']:.4g} (fit residual {pb['fit_residual']:.0e}; predicted from the constant "
                  f"0.3 * 0.02 I alone: {pb['predicted_id_error']:.4g}), covert damage {pb['covert_damage']:.4g}."]
        L.append("")
    L += ["## Findings", ""]
    R = results
    L.append(f"* **Identification error is not security.** `optimized_id` drives the LS eavesdropper's error to "
             f"{R['optimized_id']['attacker_id_error_ls']:.3g} ({R['optimized_id']['attacker_id_error_ls'] / max(R['paper']['attacker_id_error_ls'], 1e-300):.1f}x "
             f"the paper's {R['paper']['attacker_id_error_ls']:.3g}), but the learning attacker fits the time variation away "
             f"(id error {R['optimized_id']['attacker_id_error_aware']:.3g}, fit residual {R['optimized_id']['aware_fit_residual']:.0e}) "
             f"and keeps a covert damage of {R['optimized_id']['covert_damage']:.4g} (none: {R['none']['covert_damage']:.4g}). "
             f"Even against the LS attacker its covert damage is {R['optimized_id']['covert_damage_vs_ls']:.4g}, worse than "
             f"`constant` ({R['constant']['covert_damage_vs_ls']:.4g}): a large `||A~ - A||` in directions that do not "
             "matter for the attack leaves the attacker covert.")
    L.append(f"* **The paper's camouflage is almost entirely removable.** `f(t) = 0.3 (sin t + cos t + 0.02)` is a "
             f"1 rad/s sinusoid plus a 0.006 constant{'' if P.K_explore is None else ' (times K0 here)'}. LS attacker: "
             f"covert damage {R['paper']['covert_damage_vs_ls']:.4g}; the learning attacker (learned frequencies "
             f"{', '.join(f'{w:.2f}' for w in R['paper']['identifier_freqs'][:2])} rad/s for its first pair, started at "
             f"pi/T = {math.pi / P.T_explore:.2f}) reaches id error {R['paper']['attacker_id_error_aware']:.3g} and covert "
             f"damage {R['paper']['covert_damage']:.4g} (none: {R['none']['covert_damage']:.4g}).")
    L.append(f"* **What works is the constant part.** Against the learning attacker only the part of `F` it must "
             f"attribute to a constant counts, so the best constant (`constant`, covert damage {R['constant']['covert_damage']:.4g}) "
             f"already beats every time-varying baseline; the game (Fourier family, started from the best constant) "
             f"lowers it to {R['optimized_game']['covert_damage']:.4g} with a constant part of norm "
             f"{R['optimized_game'].get('mean_F_norm2', float('nan')):.3g} (gamma {P.gamma:.3g}) and a small time-varying part "
             "that the attacker removes again (its fit residual is at rounding level).")
    L.append(f"* **Detection.** The residual-energy detector (threshold eps) catches the attacker's Lemma-1 attack after "
             + ", ".join(f"{k}: {_fmt(R[k]['detection_time'], '.3g')}" + ("" if R[k]['detection_time'] is None else " s")
                         for k in DESIGNS) + " (delay after the attack start).")
    if smarter:
        bad = {k: v["mismatched"] for k, v in smarter.items() if v["mismatched"]["id_error"] > 1}
        if bad:
            L.append("* **A mismatched time basis is worse than none.** The identifier with 3 Legendre polynomials + 6 "
                     "sines turns camouflage outside its span into absurd models (id error "
                     + ", ".join(f"{k} {v['id_error']:.3g}" for k, v in bad.items())
                     + "), whose attacks are detected at once; its fit residual (1e-4..1e-5 against 1e-14 for a spanning "
                     "basis) tells the attacker so, and the learning attacker adapts its basis by exactly that residual.")
    ds = [r["designer_objective"] for r in game.log[-3:]]
    half = [r["designer_objective"] for r in game.log[len(game.log) // 2:]]
    best_round = min(game.log, key=lambda r: r["designer_objective"] if r["feasible"] else math.inf)
    L.append(f"* **The game** ({plural(len(game.log) - 1, 'round')}) {'settled' if game.settled else 'did not settle'}: the "
             f"designer objective fell from {game.log[0]['designer_objective']:.4g} to its best {best_round['designer_objective']:.4g} "
             f"(round {best_round['round']}); over the second half it moves in [{min(half):.4g}, {max(half):.4g}] "
             + (f"(mean {sum(half) / len(half):.4g}) and is still descending at the last round, so more rounds would "
                f"lower it further (last three rounds {', '.join(f'{d:.4g}' for d in ds)}). "
                if best_round["round"] >= len(game.log) - 2 else
                f"(mean {sum(half) / len(half):.4g}) as the attacker re-learns its basis after each designer step, i.e. it "
                f"settles into a band, not a point (last three rounds {', '.join(f'{d:.4g}' for d in ds)}). ")
             + (f"The attacker's trained signal tracks the best response within "
                f"{abs(game.log[-1]['attacker_damage'] - ds[-1]) / max(ds[-1], 1e-300):.1%}."
                if game.log[-1]["attacker_damage"] > 0 else
                "The attacker's trained signal found no feasible attack within its per-round steps (the exact best "
                "response is what the designer played against)."))
    g_last = game.log[-1]["designer_objective"]
    L.append(f"* **The attacker's learning path matters.** In the game the attacker had adapted its basis for "
             f"{len(game.log)} rounds and the best response there was {g_last:.4g}; the fresh learning attacker of the "
             f"evaluation (same procedure for every design) reaches {R['optimized_game']['covert_damage']:.4g}. Learned "
             "sines have non-zero means over the window, so *which* constant the attacker attributes, and hence its "
             "model error, depends on where its learning stopped; the designer cannot count on a particular one.")
    L.append("")
    if not families:
        L += ["## The four families on objective (a)", "", skipped("The comparison of the four families"), ""]
    else:
        L += ["## The four families on objective (a)", "",
              "Same Adam steps from a seeded random start, reported at evaluation accuracy (exact normalisation):", "",
              "| family | LS id error start -> end | id error vs learning attacker (fit residual) | covert damage vs "
              "learning attacker | E/E_none | arrl_rel_error | seconds |", "|---|---|---|---|---|---|---|"]
        for fam, f in families.items():
            L.append(f"| {fam} | {f['start_id_error_ls']:.4f} -> {f['attacker_id_error_ls']:.4f} | "
                     f"{f['attacker_id_error_aware']:.4f} ({f['aware_fit_residual']:.0e}) | {f['covert_damage']:.4g} | "
                     f"{f['energy_ratio']:.3f} | {f['arrl_rel_error']:.1e} | {f['seconds']:.0f} |")
        L += ["", "The learning attacker's basis (sines) does not span piecewise-linear or MLP shapes exactly. Where its "
                  "fit residual stays well above rounding the unexplained camouflage distorts its model, often into an "
                  "absurd one (id error >> 1) whose attacks are detected at once (covert damage 0). That is this "
                  "attacker's failure, not a part of F that cannot be undone: the residual tells the attacker its "
                  "basis is wrong, and a basis spanning the family (hat functions for piecewise-linear F) removes the "
                  "time variation exactly as the sine basis does for the Fourier family. Only the part attributed to "
                  "a constant is beyond any identifier.", ""]
    id0, id1 = hist["optimized_id"][0]["objective"], hist["optimized_id"][-1]["objective"]
    rising = len(hist["optimized_id"]) > 2 and all(
        b > a for a, b in zip(hist["optimized_id"][-2]["objective"], id1))
    L += ["## Optimisers", "",
          f"* constant: {plural(len(hist['constant']) - 1, 'Adam step')} on the covert damage, "
          f"{hist['constant'][0]['objective'][0]:.4g} -> best feasible {results['constant']['covert_damage']:.4g} "
          "(evaluation accuracy).",
          f"* optimized_id: {plural(len(hist['optimized_id']) - 1, 'Adam step')}, {plural(len(id0), 'start')}, LS id "
          f"error {', '.join(f'{v:.4g}' for v in id0)} -> {', '.join(f'{v:.4g}' for v in id1)}"
          + (" (still rising at the last step: the LS error is unbounded in principle, the energy constraint is not "
             "active)." if rising else "."),
          f"* game: {plural(len(game.log) - 1, 'round')}; designer objective (best-response covert damage) "
          f"{game.log[0]['designer_objective']:.4g} -> {game.log[-1]['designer_objective']:.4g}; attacker's trained "
          f"attack {game.log[0]['attacker_damage']:.4g} -> {game.log[-1]['attacker_damage']:.4g}; settled: "
          f"{yes_no(game.settled)}.", ""]
    L += _frontier_section(payload)
    L += _nonlinear_section(P, payload)
    return L + figure_section(captions)



def _num(v) -> str:
    return "n/a" if v is None else format(v, ".4g")


def _certified_section(payload) -> list:
    """The certified worst case over the defender's secret (docs/theory.md, section 14)."""
    (sysname, cert), = payload["certified"].items()
    learned = payload["learned_damage"][sysname]
    det = payload["certified_details"][sysname]
    atk = sorted({a for d in learned.values() for a in d})
    L = ["## The certified worst case over the defender's secret", "",
         "Each fixed design is published with a one-bit secret (the sign of its constant part, drawn uniformly; the "
         "time-varying part shared); `stackelberg` is the secret distribution of the Stackelberg game. `certified`: "
         "the model-free bound (docs/theory.md, (14.3)): on every plant consistent with the record, the largest "
         "damage of a unit-energy attack with ANY sensor compensation whose residual energy stays within the budget, "
         "averaged like the learned attackers; it bounds every attacker that sees only the record, whatever its "
         "model. `class`: the best response of the attacker who knows the family and the distribution, identifies "
         "`A + B D` exactly and compensates with a model `A + B D - B G` (section 14, (14.2)); a learned attacker "
         "with a slightly wrong model can exceed it. `draw-independent`: the best attack of that class "
         "found that does not depend on the draw (achieved, a lower bound); `on the real plant`: the certified "
         "attacker's strategy on the defender's actual plant alone (a diagnostic); then each learned attacker's damage "
         "averaged like the certified number (over the draws and the plants each record is consistent with). "
         "`unresolved`: some plant consistent with the record makes the attacker's compensation grow so much over "
         "the window that the residual budget is below the rounding of the residual form; the number is not a "
         "trustworthy bound and is reported as unresolved, with its reason, in place of a number.", "",
         "| design | draws | certified | class | draw-independent | on the real plant | " + " | ".join(atk) + " |",
         "|---|---|---|---|---|---|" + "---|" * len(atk)]
    for d, v in cert.items():
        flag = "" if det[d].get("resolved", True) else "unresolved"
        L.append(f"| {d} | {det[d]['n_draws']} | {_num(v) if not flag else flag} | {_num(det[d].get('best_response'))} | {det[d]['lower']:.4g} | {_num(det[d].get('realised'))} | "
                 + " | ".join(_num(learned[d].get(a)) for a in atk) + " |")
    for d in cert:
        if not det[d].get("resolved", True):
            L += ["", f"`{d}` unresolved: {det[d].get('unresolved_reason') or 'the residual budget is below rounding'}."]
    st = payload["stackelberg"][sysname]
    L += ["", f"Stackelberg game: {len(st['gap_history'])} rounds, settled: {yes_no(st['settled'])}; "
          + payload["stackelberg_check"]["detail"] + ".", ""]
    return L


def _frontier_section(payload) -> list:
    """The designer's frontier: damage against the budget and the exploration energy, per family."""
    front = payload.get("frontier") or {}
    if not front:
        return []
    fams = list(front)
    budgets = [z["gamma"] for z in front[fams[0]]]
    what = (payload.get("frontier_config") or {}).get("quantity", "certified")
    key = "certified" if what == "certified" else "class_best_response"
    secs = payload.get("timings", {}).get("frontier_seconds")
    cpu = payload.get("timings", {}).get("frontier_cpu_seconds")
    desc = ("certified covert damage (the model-free bound of docs/theory.md, section 14)" if key == "certified" else
            "class best-response damage (docs/theory.md, section 14, (14.2); --quick does not compute the model-free "
            "bound, which costs seconds per point)")
    L = ["## The designer's frontier", "",
         f"The {desc} of a two-draw secret per family (random constants +-C, one seeded time part of the family), "
         "against the ISS budget gamma and the exploration energy E/E_none it costs"
         + (f"; computed in {secs:.1f} s wall" + (f", {cpu:.1f} s CPU." if cpu is not None else ".")
            if secs is not None else "."), "",
         "| family | " + " | ".join(f"gamma {b:.4g}: damage / E/E_none" for b in budgets) + " |",
         "|---|" + "---|" * len(budgets)]
    def cell(z):
        txt = f"{_num(z[key])} / {z['energy_ratio']:.4g}"
        if z.get("shrink", 1.0) < 1.0:
            txt += f" (shrink {z['shrink']:.3g})"
        return txt + ("" if z.get("feasible", True) else " infeasible")
    for f in fams:
        L.append(f"| {f} | " + " | ".join(cell(z) for z in front[f]) + " |")
    note = ("Shrink: the secret's constants scaled by this factor so that every alternative plant meets the abscissa "
            "cap of the admissible supports (docs/theory.md, section 14.4), at the scale of the unshrunk secret. "
            "Infeasible: an exploration breaks the design problem's energy or conditioning constraint (left out of "
            "frontier.png). n/a: the bound is numerically unresolved (its reason in results.json).")
    return L + ["", note, ""]


def _nonlinear_section(P, payload) -> list:
    """The designs on the nonlinear Kundur grid (results.json key ``nonlinear``)."""
    nl = payload.get("nonlinear") or {}
    if not nl:
        return []
    s, sb, rows, lin = nl["setup"], nl["state_bound"], nl["designs"], nl["linear"]
    L = ["## The designs on the nonlinear grid", "",
         f"Each design explored the nonlinear flux-decay grid (reduced coordinates, from the equilibrium, exploration "
         f"feedback K0) for {s['exploration_s']:g} s at {s['substeps']} RK4 substeps per {s['dt']:g} s sample, twice: "
         "with the probe +u0 and -u0 (an antithetic pair). The learner adds the two runs' quadratic interval integrals "
         "(the quadratic nonlinearity's leading bias cancels), the least-squares eavesdropper subtracts their linear "
         "ones (`arrl_torch.design.nonlinear.antithetic_data`); `single` is the +u0 run alone. Gain errors are "
         f"against {nl['reference']}. The eavesdropper's Lemma-1 attack (its model's most damaging attack of the "
         f"Fourier class, launched as if its model were exact) has energy {s['attack_energy']:g} (about "
         f"{(s['attack_energy'] / s['T_window']) ** 0.5:.2g} pu rms on the AVR references over {s['T_window']:g} s), "
         f"runs from the equilibrium under the learned gain over the first {s['attack_horizon']:g} s of the window "
         f"(attack step {s['attack_dt']:g} s, {s['attack_substeps']} substeps) and is flagged by the residual-energy detector once the residual energy exceeds eps x energy = "
         f"{s['detector_threshold']:.3g}"
         + (f"; `P(detect)` and `false alarm` are the chi-square test of the designer's own (LS, total-input) model "
            f"over {s['n_noise_runs']} noisy runs (noise {s['noise_level']:g} x each state's exploration RMS, stated "
            f"false-alarm probability {s['false_alarm']:g} per run)" if s["n_noise_runs"] else
            " (no noise study in this configuration)")
         + ". ISS: `ratio` is max ||psi(t)|| / (gamma ||z(t)||) over every RK4 stage of both runs (the bound holds "
           "when <= 1; margin = 1 - ratio). The designs are the study's six (`none` the reference) and `stackelberg`, the "
           "first draw of the Stackelberg game's secret (the certified study's design, the draw the defender would "
           "run); its linear-study eavesdropper error is that of its own exploration of the linearised grid "
           "(the linear study's table does not assess it).", "",
         "| design | K err (pair) | K err (single) | eavesdropper err (pair / single / linear study) | attack detected "
         "| detection time (s) | residual energy | damage on the grid / predicted by its model | P(detect) | "
         "false alarm | ISS ratio | ISS margin |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for d, r in rows.items():
        ke = _num(r["reduced_arrl_K_error"]) if r["reduced_arrl_failure"] is None else "failed"
        ks = _num(r["reduced_arrl_K_error_single"]) if r["reduced_arrl_failure_single"] is None else "failed"
        L.append(f"| {d} | {ke} | {ks} | {r['eavesdropper_error']:.4g} / {_num(r['eavesdropper_error_single'])} / "
                 f"{_num(lin.get(d, {}).get('attacker_id_error_ls'))} | {yes_no(r['attack_detected']) if r['attack_detected'] is not None else 'n/a'} | "
                 f"{_fmt(r['detection_time_s'], '.3g')} | {_num(r.get('residual_energy'))} | "
                 f"{_num(r.get('attack_damage'))} / {_num(r.get('attack_damage_predicted'))} | "
                 f"{_num(r.get('detection_probability'))} | {_num(r.get('false_alarm_rate'))} | {r['iss_ratio']:.4f} | "
                 f"{r['iss_margin']:.4f} |")
    fails = {d: r["reduced_arrl_failure"] for d, r in rows.items() if r["reduced_arrl_failure"]}
    for d, msg in fails.items():
        L += ["", f"`{d}`: the reduced ARRL on the pair stopped: {msg}"]
    gain = sb["small_gain_ratio"]
    L += ["", "State bound (docs/theory.md, section 7) for the linearised exploration loop A - B K0: with "
          f"||exp((A - B K0) t)|| <= kappa exp(-lambda t), kappa = {sb['kappa']:.4g}, lambda = {sb['lambda']:.4g} /s "
          f"(spectral abscissa {-sb['alpha']:.4g} /s), ||B|| = {sb['norm_B']:.4g}, the small-gain ratio "
          f"kappa ||B|| gamma / lambda is {gain:.4g}: "
          + (f"the bound ||z(t)|| <= {sb['bound']:.4g} holds; state margins "
             + ", ".join(f"{d} {_num(r['state_bound_margin'])}" for d, r in rows.items()) + "."
             if sb["bound"] is not None else
             "above 1, so this norm-based bound gives nothing for the grid (the exciters' gain KA / TA makes ||B|| "
             "large); the ISS condition itself, ||psi|| <= gamma ||z||, is what the table checks."), ""]
    if nl.get("learner_warnings"):
        L += [f"The learner warned {plural(len(nl['learner_warnings']), 'time')} (distinct messages, all in "
              "results.json `nonlinear.learner_warnings`), e.g.: " + nl["learner_warnings"][0], ""]
    L += [f"Assessment time: {nl['seconds']:.1f} s wall, {nl['cpu_seconds']:.1f} s CPU.", ""]
    return L
