"""Figures and small report helpers of the New England 39-bus study (experiments/ne39.py).

Every figure function takes plain arrays/dicts from the study, writes one PNG into ``out`` (a
:class:`arrl_torch.sweep.RunFolder`, which records it, or a directory path) atomically and returns its file
name.
"""
from __future__ import annotations

import math
import pathlib

import numpy as np

from _common import atomic_path, pyplot, write_text
from _plots import PNG_OPTIONS, tight_layout

__all__ = ["fig_power_flow", "fig_modes", "fig_mode_shapes", "fig_convergence", "fig_attack", "fig_residual",
           "fig_sweep", "fig_design", "fig_nonlinear_camouflage", "report_nonlinear_camouflage", "g", "md_table",
           "write_report"]


def g(v, spec=".3g") -> str:
    """A number for the report (``none`` for None / NaN)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "none"
    return format(v, spec)


def md_table(header, rows) -> list:
    """Markdown table lines."""
    cell = lambda c: str(c).replace("|", "\\|")  # noqa: E731
    return (["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows])


def _save(fig, out, name):
    plt = pyplot()
    tight_layout(fig)
    if hasattr(out, "savefig"):                   # a RunFolder: atomic, and listed in its COMPLETE marker
        out.savefig(fig, name, dpi=130, **PNG_OPTIONS)
    else:
        with atomic_path(pathlib.Path(out) / name) as tmp:
            fig.savefig(tmp, format="png", dpi=130, **PNG_OPTIONS)
    plt.close(fig)
    return name


def fig_power_flow(out, pf, table_vm, table_va):
    """Bus voltage magnitudes and angles of the solved flow against the table's stored solution."""
    plt = pyplot()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.2, 4.6), sharex=True)
    ids = np.array(pf["bus"])
    a1.plot(ids, pf["vm"], "o-", ms=3, lw=0.8, label="Newton-Raphson (this model)")
    a1.plot(ids, table_vm, "x", ms=4, color="C3", label="datane.m stored solution")
    a2.plot(ids, pf["va_deg"], "o-", ms=3, lw=0.8, label="Newton-Raphson (this model)")
    a2.plot(ids, table_va, "x", ms=4, color="C3", label="datane.m stored solution")
    a1.set_ylabel("|V| (pu)")
    a2.set_ylabel("angle (deg)")
    a2.set_xlabel("bus")
    a1.legend(fontsize=7)
    a1.set_title("Power flow of the table as given (bus 7: 8.40 pu reactive load)", fontsize=9)
    return _save(fig, out, "ne39_power_flow.png")


def fig_modes(out, loops: dict):
    """Electromechanical modes (damping vs frequency) of several loops; ``loops[label] = list of modes``."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for (label, modes), mk in zip(loops.items(), "osd^v"):
        em = [m for m in modes if m["kind"] != "other"]
        ax.plot([m["freq_hz"] for m in em], [100 * m["damping_ratio"] for m in em], mk, ms=5, label=label,
                fillstyle="none")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.axhline(5.0, color="0.6", ls=":", lw=0.8, label="5 % damping")
    ax.set_xlabel("mode frequency (Hz)")
    ax.set_ylabel("damping ratio (%)")
    ax.set_title("Electromechanical modes of the 38-state linearisation", fontsize=9)
    ax.legend(fontsize=7)
    return _save(fig, out, "ne39_modes.png")


def fig_mode_shapes(out, modes: list, n_machines: int):
    """Signed speed participation per machine for each electromechanical mode (who swings against whom)."""
    plt = pyplot()
    em = [m for m in modes if m["kind"] != "other"]
    M = np.zeros((len(em), n_machines))
    for r, m in enumerate(em):
        ang = np.array([a for _, a in m["speed_shape"]])
        top = m["groups"][0][0] - 1
        sign = np.sign(np.cos(np.deg2rad(ang - ang[top])))
        p = np.array([m["participation"][f"omega{i + 1}"] for i in range(n_machines)])
        M[r] = sign * p / p.max()
    fig, ax = plt.subplots(figsize=(6.4, 0.45 * len(em) + 1.4))
    im = ax.imshow(M, cmap="coolwarm", vmin=-1, vmax=1, aspect="auto")
    ax.set_xticks(range(n_machines), [f"G{i + 1}" for i in range(n_machines)])
    ax.set_yticks(range(len(em)), [f"{m['freq_hz']:.2f} Hz ({m['kind']})" for m in em], fontsize=7)
    ax.set_xlabel("machine")
    cb = fig.colorbar(im, ax=ax)
    cb.set_label("speed participation / max, signed by phase group", fontsize=7)
    ax.set_title("Open-loop mode shapes: red swings against blue", fontsize=9)
    return _save(fig, out, "ne39_mode_shapes.png")


def fig_convergence(out, histories: dict, K_ref):
    """Relative gain error per policy-iteration step; ``histories[label] = (k+1, m, n) array``."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 3.2))
    for label, Kh in histories.items():
        err = np.linalg.norm(Kh - K_ref, axis=(-2, -1)) / np.linalg.norm(K_ref)
        ax.semilogy(np.arange(len(err)), np.maximum(err, 1e-17), marker="o", ms=3, label=label)
    ax.set_xlabel("policy iteration k")
    ax.set_ylabel(r"$\|K_k - K^*\|_F / \|K^*\|_F$")
    ax.set_title("Learning on the linearised grid (1,083 unknowns)", fontsize=9)
    ax.legend(fontsize=7)
    return _save(fig, out, "ne39_K_convergence.png")


def fig_attack(out, runs: dict, speed_slice, T_attack):
    """Actual and measured speed deviations (Hz) in the attack window, both designs (2 x 2 panels)."""
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(8.0, 5.0), sharex=True)
    for col, (label, cl) in enumerate(runs.items()):
        t = cl.t.numpy()
        for row, (y, what) in enumerate(((cl.x, "actual"), (cl.xbar, "measured"))):
            ax = axes[row, col]
            w = y[..., speed_slice].detach().numpy() / (2 * math.pi)
            for j in range(w.shape[-1]):
                ax.plot(t, w[:, j], lw=0.7, label=f"G{j + 1}")
            ax.axvline(T_attack, color="k", ls=":", lw=0.8)
            ax.set_title(f"{label}: {what}", fontsize=8)
            ax.set_ylabel(r"$\Delta f$ (Hz)")
            if row == 1:
                ax.set_xlabel("t (s)")
    axes[0, 0].legend(ncol=5, fontsize=6, loc="lower left")
    fig.suptitle("Covert attack on the AVR references (dotted: attack starts)", fontsize=9)
    return _save(fig, out, "ne39_attack_freq.png")


def fig_residual(out, runs: dict, stats: dict, T_attack):
    """Residual norm of the measured states and the chi-square statistic against its threshold."""
    plt = pyplot()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.4, 5.0), sharex=True)
    for (label, cl), c in zip(runs.items(), ("C0", "C3")):
        t = cl.t.numpy()
        r = np.linalg.norm((cl.xbar - cl.x_attack_free).detach().numpy(), axis=-1)
        a1.semilogy(t, np.maximum(r, 1e-18), c, lw=1, label=label)
        a2.semilogy(t, np.maximum(stats[label]["chi2_attacked"].numpy(), 1e-3), c, lw=0.7, label=f"{label}, attacked")
    last = list(runs)[-1]
    a2.semilogy(runs[last].t.numpy(), np.maximum(stats[last]["chi2_attack_free"].numpy(), 1e-3), "0.6", lw=0.5,
                label=f"{last}, attack-free")
    a2.axhline(stats[last]["chi2_threshold"], color="k", ls="--", lw=0.8, label="threshold")
    for ax in (a1, a2):
        ax.axvline(T_attack, color="k", ls=":", lw=0.8)
        ax.legend(fontsize=7, loc="upper left")
    a1.set_ylabel(r"$\|\bar z - \bar z_{\mathrm{attack\ free}}\|$ (mixed units)")
    a2.set_ylabel(r"$\chi^2$ statistic (dimensionless)")
    a2.set_xlabel("t (s)")
    a1.set_title("Residual of the measured states and the residual detector", fontsize=9)
    return _save(fig, out, "ne39_residual_detector.png")


def fig_sweep(out, sweep: list, floor: float, floor_label: str):
    """Learned-gain error on the nonlinear grid against the probe amplitude."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.4, 3.4))
    styles = (("rel_error_alg1", "Algorithm 1", "o", "-", "C0"), ("rel_error_arrl", "ARRL", "s", "-", "C1"),
              ("rel_error_alg1_antithetic", "Algorithm 1, antithetic pair", "o", "--", "C0"),
              ("rel_error_arrl_antithetic", "ARRL, antithetic pair", "s", "--", "C1"))
    for key, lab, mk, ls, c in styles:
        pts = [(e["amplitude"], e[key]) for e in sweep if e.get(key) is not None]
        if pts:
            ax.loglog(*zip(*pts), marker=mk, ls=ls, color=c, label=lab)
    ax.axhline(floor, color="0.5", ls=":", lw=0.8, label=floor_label)
    ax.set_xlabel("probe amplitude (pu on the AVR references)")
    ax.set_ylabel(r"$\|K - K^*\|_F / \|K^*\|_F$")
    ax.set_title("Learning on the nonlinear grid", fontsize=9)
    ax.legend(fontsize=6)
    return _save(fig, out, "ne39_nonlinear_sweep.png")


def fig_design(out, designs: dict):
    """Eavesdropper error and covert damage of each camouflage design."""
    plt = pyplot()
    names = list(designs)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(7.6, 3.2))
    a1.bar(names, [designs[k]["attacker_id_error_ls"] for k in names], color="C0")
    a1.set_ylabel(r"LS eavesdropper $\|\tilde A - A\|_F / \|A\|_F$")
    a2.bar(names, [max(designs[k]["covert_damage"], 1e-12) for k in names], color="C3")
    a2.set_yscale("log")
    a2.set_ylabel(r"covert damage $d(\varepsilon)$ (normalised units)")
    for ax in (a1, a2):
        ax.set_xlabel("camouflage design")
        ax.tick_params(axis="x", labelsize=7, rotation=20)
    a1.set_title("eavesdropper's model error", fontsize=9)
    a2.set_title("largest covert damage of a unit attack", fontsize=9)
    return _save(fig, out, "ne39_design.png")


# ----------------------------------------------------------------------------------------------- report
def write_report(path, r, cfg):
    pf, lin, nl, att = r["power_flow"], r, r["nonlinear"], r["attack"]
    L = [f"# New England 39-bus grid study ({'--quick' if cfg['quick'] else 'full run'}, seed {cfg['seed']})", "",
         f"Generated by `experiments/ne39.py` in {r['runtime_s']:.0f} s; every number is in `results.json`. "
         "Model, data and their differences from MATPOWER's case39: `docs/ne39.md`.", "", "## Acceptance", ""]
    L += md_table(["check", "measured", "bound", "passed"],
                  [(c["label"], *((c["value"], c["bound"]) if isinstance(c["bound"], bool) else
                                  (g(c["value"], ".2e"), f"<= {c['bound']:.0e}")), c["passed"])
                   for c in r["acceptance_checks"].values()])
    L += report_data(r)
    L += ["", "## Power flow", "", f"Newton-Raphson from the table's stored voltages, reactive limits off, "
          f"{pf['iterations']} iterations, max mismatch {pf['max_mismatch']:.1e} pu (recomputed). " + (
              f"pandapower from the same data: max |dV| {pf['pandapower']['max_abs_dvm_pu']:.1e} pu, max |dtheta| "
              f"{pf['pandapower']['max_abs_dva_rad']:.1e} rad." if pf["pandapower"] else
              f"An independent solver on the same data (--quick: {pf['independent_flow']['reference']}): max |dV| "
              f"{pf['independent_flow']['max_abs_dvm_pu']:.1e} pu, max |dtheta| "
              f"{pf['independent_flow']['max_abs_dva_rad']:.1e} rad." if pf.get("independent_flow") else
              "pandapower: not installed."),
          "The table's loads give a lower voltage profile than its stored solution (bus 7 at "
          f"{pf['vm'][6]:.3f} pu: its 8.40 pu reactive load is ten times MATPOWER's); figure `ne39_power_flow.png`.", ""]
    L += md_table(["bus", "type", "V (pu)", "theta (deg)", "P_G (pu)", "Q_G (pu)"],
                        [(b, t, f"{v:.4f}", f"{a:.2f}", f"{p:.3f}", f"{qg:.3f}") for b, t, v, a, p, qg in
                         zip(pf["bus"], pf["type"], pf["vm"], pf["va_deg"], pf["p_gen"], pf["q_gen"]) if t != "pq" or b == 29])
    L += ["", "## Electromechanical modes", "", "Open loop (38 states); machines whose speed participation is at least "
          "10 % of the largest, in two groups swinging against each other (`ne39_mode_shapes.png`).", ""]
    L += md_table(["f (Hz)", "damping", "kind", "swing together", "against"],
                        [(f"{m['freq_hz']:.3f}", f"{m['damping_ratio']:+.3f}", m["kind"], m["groups"][0], m["groups"][1])
                         for m in r["modes"]])
    L += ["", "Closed-loop damping (least-damped electromechanical mode):", ""]
    L += md_table(["loop", "least damping", "at f (Hz)", "max Re(lambda)"],
                        [(k, f"{v['min_damping']:+.3f}", f"{v['freq_hz']:.3f}", f"{v['max_real']:+.3f}")
                         for k, v in r["damping"].items()])
    L += ["", "## Learning on the linearised model", "",
          f"Probe: {cfg['probe']['n_sines']} sines per channel, log-uniform in {cfg['probe']['band_rad_s'][0]:g}-"
          f"{cfg['probe']['band_rad_s'][1]:g} rad/s, amplitude {cfg['probe']['amplitude']:g} pu, from a random initial state "
          f"of the same size (`x0 = a N(0, I)`), around `K0`; {lin['intervals']} intervals of {cfg['dt']:g} s "
          f"({cfg['T_arrl']:g} s, time-bandwidth bound {2 * cfg['probe']['band_rad_s'][1] * cfg['T_arrl'] / math.pi:.0f}); "
          f"{cfg['substeps_linear']} RK4 substeps per interval"
          + (f" (the learner merges them into {lin['learn_intervals']} intervals of {lin['learn_interval_s']:g} s)"
             if "learn_intervals" in lin else "") + "; camouflage `F(t) = f(t) 0.3 K0` with `||F(t)|| <= gamma = "
          f"{r['camouflage_gamma']:.4g}`. The rank of `[Ixx Ixu]` is bounded by the time-bandwidth product of the "
          "data, about `2 w_max T / pi` (products of the probe's sines reach `2 w_max`): 15 s of a 1-100 rad/s probe "
          "give rank ~ 935 < 1,083 whatever the interval length. From the equilibrium, machine 10's E'q (no exciter, "
          "`Xd - X'd` = 0.014 pu) is barely excited and the data are ill-conditioned; the random initial state fixes "
          "that. Learning uses the states divided by their RMS over the exploration (in raw coordinates the "
          "iteration matrix has cond > 1e11 and learn() refuses it).", ""]
    L += md_table(["", "Algorithm 1", "reduced ARRL"], [
        ("rel. error vs control.lqr", g(lin["rel_error_alg1"], ".2e"), g(lin["rel_error_arrl"], ".2e")),
        ("rank / required", "%d / %d" % tuple(lin["rank"]["alg1"]), "%d / %d" % tuple(lin["rank"]["arrl"])),
        ("cond (normalised)", g(lin["cond"]["alg1"], ".2e"), g(lin["cond"]["arrl"], ".2e")),
        ("relative LS residual", g(lin["ls_residual"]["alg1"], ".1e"), g(lin["ls_residual"]["arrl"], ".1e")),
        ("iterations", lin["iterations"]["alg1"], lin["iterations"]["arrl"])])
    if "estimated_error_alg1" in lin:
        arrl = (f"; reduced ARRL: estimated {lin['estimated_error_arrl']:.1e}, measured {lin['rel_error_arrl']:.1e} "
                f"(at {cfg['substeps_check']} substeps: {lin['rel_error_arrl_half_substeps']:.1e})"
                if "estimated_error_arrl" in lin else "")
        L += ["", f"Estimated error from the data alone (Richardson: the same explorations at {cfg['substeps_check']} "
              f"substeps, `|K_h - K_2h| / 15`): Algorithm 1 estimated {lin['estimated_error_alg1']:.1e}, measured "
              f"{lin['rel_error_alg1']:.1e} (at {cfg['substeps_check']} substeps: "
              f"{lin['rel_error_alg1_half_substeps']:.1e}){arrl}. The error is RK4 truncation, fourth order in the step."]
    if "K_error_estimate_learn" in lin:
        ke = lin["K_error_estimate_learn"]
        L += ["", f"`learn()`'s own estimate (`LearnResult.K_error_estimate`: every data entry perturbed at random by "
              f"the recorded relative RK4 error {g(lin.get('data_rel_error'), '.1e')}, propagated through the fixed point, "
              f"times 10): Algorithm 1 {g(ke['alg1'], '.1e')}, reduced ARRL {g(ke['arrl'], '.1e')}. It bounds an "
              "unstructured data error; RK4's error is smooth along the record and moves the gain far less, as the "
              "Richardson estimate and the measured error show."]
    L += report_nonlinear(nl) + ["", "## Covert attack and detection (linearised grid)", "",
          f"Attack {cfg['T_attack']:g}-{cfg['T_end']:g} s, sines of {cfg['attack']['amplitude']:g} pu on the nine AVR "
          "references; the eavesdropper fits `(A~, B~)` by least squares to the recorded `z, u`.", ""]
    rows = [("attacker_id_error", ".2e"), ("designer_id_error", ".2e"), ("residual_energy", ".3e"),
            ("hidden_energy", ".3e"), ("residual_to_hidden", ".2e"), ("detected", ""), ("detection_time", ".3g"),
            ("detection_rate", ".3g"), ("false_alarm_rate", ".3g"), ("attack_free_flagged", "")]
    L += md_table(["", "nominal", "ARRL"], [(k, *(g(att[d][k], sp) if sp else att[d][k] for d in ("nominal", "arrl")))
                                                 for k, sp in rows])
    if r.get("design"):
        dz = r["design"]
        L += ["", "## Designed camouflage (normalised coordinates)", "",
              f"Design problem (arrl_torch.design): the linearised grid in the states divided by their RMS, "
              f"{dz['T_explore']:g} s of the same probe and initial state around `K0`, ISS bound gamma = {dz['gamma']:.4g} "
              f"(the paper's f times `0.3 K0`), Fourier attack class of unit energy over the attack window. The detector "
              f"threshold eps = {dz['eps']:.3g} is the median residual energy of the unit attacks against the paper's "
              f"camouflage (its residual Gramian's eigenvalues span {dz['paper_residual_gramian_eig'][0]:.3g}-"
              f"{dz['paper_residual_gramian_eig'][1]:.3g}). At the measurement-noise threshold (an attack of the attack "
              f"study's energy, {dz['attack_energy']:.3g} pu^2 s, covert below the noise's residual energy: eps = "
              f"{dz['eps_noise']:.3g}) no unit attack stays covert against the paper's camouflage, and the damage "
              "objective is flat. 'best constant': `F` constant on the PSS entries, Adam on the covert damage; "
              "'optimised Fourier': a Fourier series on the same entries from a random start, Adam on the LS "
              f"eavesdropper's error; {len(dz['constant_history']) - 1} steps each (`optimize`), reported by "
              "`assess_design` (aware = the camouflage-aware identifier of arrl_torch.adversary).", ""]
        ks = [("sup_norm_F", ".4g"), ("energy_ratio", ".3f"), ("arrl_rel_error", ".1e"), ("attacker_id_error_ls", ".3e"),
              ("attacker_id_error_aware", ".3e"), ("covert_damage", ".4g"), ("unconstrained_damage", ".4g"),
              ("detection_time", ".3g")]
        names = [k for k in dz if isinstance(dz[k], dict)]
        L += md_table(["design"] + [k for k, _ in ks], [[n] + [g(dz[n][k], sp) for k, sp in ks] for n in names])
    L += report_nonlinear_camouflage(r.get("nonlinear_camouflage"))
    L += report_cost(r)
    L += ["", "## Figures", ""] + [f"* `{f}`" for f in r["figures"]] + [""]
    write_text(path, "\n".join(L))


def report_cost(r) -> list:
    """Run time, the parts' times and peak memory."""
    pr = r.get("provenance", {})
    L = ["", "## Cost", "", f"Wall time {r['runtime_s']:.0f} s in this process"
         + (f" ({r['runtime_s_including_resumed_parts']:.0f} s with the parts resumed from an interrupted run: "
            f"{', '.join(r['resumed_parts'])})" if r.get("resumed_parts") else "")
         + f"; peak resident memory {g(r.get('peak_memory_mb'), '.0f')} MiB; {pr.get('threads')} torch thread(s), "
         f"{pr.get('cpu_count')} CPUs ({pr.get('cpu_model')}), load average at the end {pr.get('load_average')}."]
    if r.get("part_times_s"):
        L += ["", "Wall time per part (s): " + ", ".join(f"{k} {v:.0f}" for k, v in r["part_times_s"].items()) + "."]
    return L


def report_data(r) -> list:
    """The case data against MATPOWER's case39, the power-flow choices and where K0 comes from."""
    mp, ql = r.get("matpower_case39"), r["power_flow"].get("q_limit_check") or {}
    L = ["", "## Data: datane.m as given, and where it differs from MATPOWER's case39", "",
         "The case is PST's `datane.m` table (bus, line, mac_con, exc_con), transcribed to "
         "`arrl_torch/systems/data/ne39_datane.json`, used as given. Where it differs from MATPOWER's case39:", "",
         "* **Reactive loads at buses 7 and 16 are ten times MATPOWER's**: 8.40 pu against 0.84 pu at bus 7, "
         "3.23 pu against 0.323 pu at bus 16. They are kept; the flow therefore has a lower voltage profile "
         "than the table's stored solution (which does not solve the table's own loads; `ne39_power_flow.png`).",
         "* **Bus 29** is marked PV in `datane.m` but has no machine: it is treated as a PQ bus whose table `Qg` "
         "(1.0 pu) is a constant injection, a net reactive load of 1.269 - 1.0 = 0.269 pu (26.9 Mvar, as in "
         "MATPOWER's case39); in the dynamic model it is a constant admittance like the loads.",
         "* **Reactive limits are off** in the power flow" + (
             f": none would bind (smallest margin of a generator's Q to the table's limits "
             f"{ql['smallest_margin_pu']:.2f} pu)." if ql and not ql.get("binding") else
             (f"; they would bind at buses {ql['binding']}." if ql else ".")),
         "* Swing bus 39 (|V| and angle from the table; MATPOWER: bus 31), buses 30-38 PV at the table's "
         "voltages; shunts, line charging and taps (from side, PST convention) as given. Machine 10, flagged "
         "as an infinite bus in `datane.m`, is a dynamic machine here.", ""]
    if mp:
        L += [f"Every per-bus difference above {mp['tolerance_pu']:g} pu against `{mp['reference']}` "
              "(computed by the study; loads net of bus 29's injection):", ""]
        fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
        L += md_table(["bus", "item", "datane.m", "MATPOWER case39", "ratio"],
                      [(d["bus"], d["item"], fmt(d["datane"]), fmt(d["matpower"]),
                        "-" if d["ratio"] is None else f"{d['ratio']:.3g}") for d in mp["differences"]])
    K0 = r["config"]["K_stab"]
    pss = r["damping"]["PSS K0"]
    L += ["", "## Initial gain K0", "",
          f"`K0` is the conventional speed stabiliser a utility already has, not derived from the model: each unit's "
          f"own speed deviation fed to its AVR reference, `v_i = {K0:g} omega_i / ws` on machines 1-9 "
          "(`FluxDecayGrid.stabilizing_gain`, the PSS gain of Kundur's Example 12.6, without washout and lead-lag "
          "filters, so a static decentralised feedback). The open loop is unstable (largest real part "
          f"{r['damping']['open loop']['max_real']:+.3f} 1/s); `A - B K0` is Hurwitz (largest real part "
          f"{pss['max_real']:+.3f} 1/s, least damping {pss['min_damping']:+.3f}), so no value iteration from data is "
          "needed to start policy iteration."]
    return L


def report_nonlinear(nl) -> list:
    if not nl:
        return ["", "## Learning on the nonlinear grid", "", "Not run with --quick."]
    keys = [k for k in ("rel_error_alg1", "rel_error_arrl", "rel_error_alg1_antithetic", "rel_error_arrl_antithetic")
            if k in nl["amplitude_sweep"][0]]
    L = ["", "## Learning on the nonlinear grid", "", f"{nl['T']:g} s explorations of the probe scaled to amplitude `a` "
         f"(and `x0 = a N(0, I)`), {nl['substeps']} RK4 substeps; error against the linearisation's LQR gain; "
         "antithetic = interval data of the `+a` and `-a` runs summed row by row (odd-order terms cancel). "
         "`none`: learn() refused the data (StabilityError: a policy evaluation not positive definite).", ""]
    L += md_table(["amplitude (pu)", "max angle dev (rad)", "max Efd dev (pu)"] + keys,
                        [[g(e["amplitude"]), g(e["max_abs_angle_rad"], ".2e"), g(e["max_abs_Efd_pu"], ".2e")]
                         + [g(e[k]) for k in keys] for e in nl["amplitude_sweep"]])
    slopes = []
    for k in keys:
        pts = [(e["amplitude"], e[k]) for e in nl["amplitude_sweep"] if e.get(k) is not None]
        sl = [f"{math.log(e2 / e1) / math.log(a2 / a1):.2f}" for (a1, e1), (a2, e2) in zip(pts, pts[1:])]
        slopes.append(f"`{k}`: {', '.join(sl) if sl else '-'}")
    return L + ["", "Local exponents `d log(error) / d log(a)` between consecutive amplitudes: " + "; ".join(slopes)
                + ". Where the error sits at the RK4 floor of the exploration the exponent is near 0."]


def fig_nonlinear_camouflage(out, nl: dict, objs: dict):
    """(d) the designs on the nonlinear grid: learner, eavesdropper, covert attack, ISS ratio."""
    plt = pyplot()
    rows = nl["designs"]
    names = list(rows)
    xs = np.arange(len(names))
    nan = lambda v: np.nan if v is None else v  # noqa: E731
    fig, ax = plt.subplots(1, 4, figsize=(17, 4.2))
    w = 0.38
    learned = nl["setup"].get("gain_learned", True)
    for k, (key, lab) in enumerate((("reduced_arrl_K_error", "antithetic pair (+u0, -u0)"),
                                    ("reduced_arrl_K_error_single", "one exploration (+u0)"))):
        v = [rows[d].get(key) for d in names]
        if not learned or (all(z is None for z in v) and not any(rows[d].get(key.replace("K_error", "failure"))
                                                                 for d in names)):
            continue
        ax[0].bar(xs + (k - 0.5) * w, [nan(z) for z in v], w, label=lab, color=f"C{k}")
        for i, z in enumerate(v):
            if z is None and rows[names[i]].get(key.replace("K_error", "failure")):
                ax[0].annotate("learner stopped", (xs[i] + (k - 0.5) * w, 0.03), xycoords=("data", "axes fraction"),
                               ha="center", va="bottom", fontsize=7, rotation=90)
    if nl["config"].get("K_tol") is not None:
        ax[0].axhline(nl["config"]["K_tol"], color="k", ls="--", lw=0.8, label=f"tolerance {nl['config']['K_tol']:g}")
    kv = [rows[d][k] for d in names for k in ("reduced_arrl_K_error", "reduced_arrl_K_error_single")
          if rows[d].get(k) is not None]
    if kv:
        ax[0].set_yscale("log")
        top = max(kv + [nl["config"].get("K_tol") or 0.0])
        ax[0].set_ylim(min(kv) / 5, top * 30)              # room for the legend and the annotations
    else:
        ax[0].set_ylim(0, 1)
    if not learned:
        ax[0].text(0.5, 0.5, "no gain learned in this configuration\n(data too short for the 1,083 unknowns)",
                   ha="center", va="center", transform=ax[0].transAxes, fontsize=8)
    ax[0].set(ylabel=r"reduced ARRL gain error $\|K - K^*\|_F / \|K^*\|_F$ (-)",
              title="learner on the nonlinear grid\n(K* = control.lqr on the linearisation)")
    if ax[0].get_legend_handles_labels()[0]:
        ax[0].legend(fontsize=6.5, loc="upper left")
    for k, (key, lab) in enumerate((("eavesdropper_error", "nonlinear record (pair)"),
                                    ("eavesdropper_error_single", "nonlinear record (+u0)"))):
        v = [rows[d].get(key) for d in names]
        if all(z is None for z in v):
            continue
        ax[1].bar(xs + (k - 0.5) * w, [np.nan if z is None else max(z, 1e-16) for z in v], w, label=lab,
                  color=f"C{k + 2}")
    ax[1].set_yscale("log")
    ev = [rows[d][k] for d in names for k in ("eavesdropper_error", "eavesdropper_error_single")
          if rows[d].get(k) is not None and rows[d][k] > 0]
    if ev:
        ax[1].set_ylim(min(ev) / 5, max(ev) * 100)
    ax[1].set(ylabel=r"LS eavesdropper error $\|\tilde A - A\|_F / \|A\|_F$ (-)", title="the eavesdropper's model error")
    ax[1].legend(fontsize=6.5, loc="upper left")
    att = (objs or {}).get("attack") or {}
    if att:
        t = att["t"].numpy()
        for j, d in enumerate(att["names"]):
            e = att["residual_energy"][j].numpy()
            ax[2].semilogy(t, np.where(e > 0, e, np.nan), color=f"C{names.index(d)}", label=d)
        ax[2].axhline(att["threshold"], color="k", ls="--", lw=0.8,
                      label=rf"threshold $\varepsilon E_a$ = {att['threshold']:.3g}")
        ax[2].legend(fontsize=6.5, loc="lower right")
    else:
        msg = ("attack traces not at hand\n(figure redrawn without the run's tensors)" if objs is None else
               "no attack run:\nno design's learner produced a gain")
        ax[2].text(0.5, 0.5, msg, ha="center", va="center", transform=ax[2].transAxes, fontsize=8)
    ax[2].set(xlabel="time since the attack start (s)",
              ylabel=r"residual energy $\int_0^t \|r\|_2^2\,d\tau$ (normalised units$^2$ s)",
              title=f"covert attack on the nonlinear grid\n(attack energy {nl['setup']['attack_energy']:g} pu$^2$ s"
                    + ("" if learned else ", under the LQR gain") + ")")
    gamma = nl["setup"]["gamma"]
    ax[3].bar(xs - 0.2, [rows[d]["iss_ratio"] for d in names], 0.4, color="C1",
              label=r"$\max_t \|\psi(t)\|_2 / (\gamma \|z(t)\|_2)$ on the trajectories")
    ax[3].bar(xs + 0.2, [rows[d]["sup_norm_F"] / gamma for d in names], 0.4, color="C0",
              label=r"$\max_t \|F(t)\|_2 / \gamma$ on the RK4 stages")
    ax[3].axhline(1.0, color="k", ls="--", lw=1, label=rf"ISS bound $\gamma$ = {gamma:.4g}")
    ax[3].set(ylabel="ratio to the ISS bound (-)", title="ISS bound on the nonlinear trajectories", ylim=(0, 1.35))
    ax[3].legend(fontsize=6.5, loc="upper left")
    for a in (ax[0], ax[1], ax[3]):
        a.set_xticks(xs)
        a.set_xticklabels(names, rotation=20, ha="right", fontsize=7)
        a.set_xlabel("camouflage design")
    return _save(fig, out, "ne39_nonlinear_camouflage.png")


def report_nonlinear_camouflage(nl) -> list:
    """(d) the designs on the nonlinear grid (results.json key ``nonlinear_camouflage``)."""
    if not nl:
        return []
    s, c, dp, rows = nl["setup"], nl["config"], nl["design_problem"], nl["designs"]
    cpu, learned = nl["cpu_seconds"], s.get("gain_learned", True)
    gain = lambda r, k: ("not learned" if not learned else  # noqa: E731
                         g(r.get(f"reduced_arrl_K_error{k}")) if r.get(f"reduced_arrl_failure{k}") is None else "failed")
    L = ["", "## Designed camouflage on the nonlinear grid", "",
         f"Designs made on the linearised grid in normalised coordinates (`design_problem`: {c['design']['T']:g} s "
         f"exploration, probe and initial state at amplitude {c['probe_amplitude']:g}, gamma = {dp['gamma']:.4g}; "
         f"best constant after {c['design']['steps']} Adam steps"
         + ("" if c["fourier"] else ", no optimised Fourier design in this configuration") + "), each run on the "
         f"nonlinear grid (`arrl_torch.design.nonlinear.assess_nonlinear`, the grid in the same normalised "
         f"coordinates): an antithetic pair of {s['exploration_s']:g} s explorations (+u0 from x0, -u0 from -x0) at "
         f"{s['substeps']} RK4 substeps per {s['dt']:g} s; gain errors against {nl['reference']}. The eavesdropper's "
         f"Lemma-1 attack (energy {s['attack_energy']:g} pu^2 s) runs from the equilibrium under "
         + ("the learned gain" if learned else "the LQR gain of the linearisation (no gain learned in this "
            "configuration: too few intervals for the 1,083 unknowns)") + f" for "
         f"{s['attack_horizon']:g} s and is flagged once its residual energy exceeds eps x energy = "
         f"{s['detector_threshold']:.3g}"
         + (f"; P(detect) / false alarm: the chi-square test of the designer's model over {s['n_noise_runs']} noisy "
            "runs" if s["n_noise_runs"] else "") + ". ISS ratio: max ||psi|| / (gamma ||z||) over every RK4 stage of "
         "both runs (<= 1: the bound holds; margin = 1 - ratio).", ""]
    L += md_table(["design", "K err (pair)", "K err (single)", "eavesdropper err (pair / single)", "detected",
                   "detection time (s)", "residual energy", "P(detect)", "false alarm", "ISS ratio", "ISS margin"],
                  [[d, gain(r, ""), gain(r, "_single"),
                    f"{g(r['eavesdropper_error'], '.4g')} / {g(r.get('eavesdropper_error_single'), '.4g')}",
                    "n/a" if r["attack_detected"] is None else ("yes" if r["attack_detected"] else "no"),
                    g(r["detection_time_s"]), g(r.get("residual_energy")), g(r.get("detection_probability")),
                    g(r.get("false_alarm_rate")), f"{r['iss_ratio']:.6f}", f"{r['iss_margin']:.6f}"]
                   for d, r in rows.items()])
    fails = {d: r["reduced_arrl_failure"] for d, r in rows.items() if r["reduced_arrl_failure"]}
    if fails:
        L += ["", "Learner stopped: " + "; ".join(f"`{d}`: {m}" for d, m in list(fails.items())[:2])
              + ("" if len(fails) <= 2 else f" (and {len(fails) - 2} more, results.json)") + "."]
    L += ["", "Left out: " + "; ".join(nl["left_out"]) + ".",
          "", f"CPU time: design problem {cpu['design_problem']:.1f} s, designs {cpu['design']:.1f} s ("
          + ", ".join(f"{k} {v:.1f} s" for k, v in cpu["design_per_optimised"].items()) + "), nonlinear assessment "
          + ", ".join(f"{k} {v:.1f} s" for k, v in cpu["assessment"].items()) + f"; total {cpu['total']:.1f} s."]
    return L
