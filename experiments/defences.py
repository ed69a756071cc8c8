"""Defence benchmark: no defence, ARRL camouflage, watermarking and moving-target defence against the covert,
replay and learned stealthy attacks, on the consensus network and the Kundur grid; and the
certainty-equivalent learner against ADP on the same noisy data.

Usage::

    python experiments/defences.py --out results/defences [--quick] [--seed S] [--threads N]

Set-up per system (docs/theory.md, section 13): the exploration of the system's study (consensus: ``A / 5``,
2 s of the paper's probe, 0.01 s samples; Kundur: the linearised grid, 8 s around the speed stabiliser
``K0``), learned by Algorithm 1 (``none``, ``watermarking``, ``mtd``: they add nothing during exploration) or
by the reduced ARRL on the camouflaged exploration (``arrl``: the paper's camouflage, ``f(t) K0`` on the
grid). The eavesdropper fits ``(A~, B~)`` to the recorded exploration. Operation is sampled at 0.01 s with
zero-order hold (arrl_torch.operation); the sensors carry white noise of ``--noise-level`` times each
state's exploration RMS. Attacks start at ``T_attack`` (consensus 10 s, Kundur 20 s) and last to ``T_end``
(14 s, 30 s; ``--quick``: consensus 6-8 s); the replay attacker records the sensors over the same length just
before ``T_attack``.
Detectors: windowed chi-square (``--window`` samples), thresholds at a 1 % per-run false-alarm rate from
attack-free calibration runs; detection counts alarms from ``T_attack``. Every (system, defence, attack)
cell is a Monte Carlo over sensor-noise draws and secret draws through arrl_torch.sweep.

Writes DIR/results.json (``ce_rel_error``, ``table``, ``ce_vs_adp``, ...), DIR/report.md (the table) and
DIR/detection_vs_cost.png; prints one PASS or FAIL line and exits non-zero when an acceptance check fails.
"""
from __future__ import annotations

import functools
import json
import math
import pathlib
import sys
import time

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _common import (Progress, check, keep_freed_memory, make_parser, prepare_out, provenance, pyplot, run,  # noqa: E402
                     set_threads, write_json, write_text)
from _lqr_ref import lqr_gain  # noqa: E402
from _plots import PNG_OPTIONS, tight_layout  # noqa: E402

from arrl_torch import (ArrlError, ScalarCamouflage, SumOfSines, consensus_network, interval_data, learn,  # noqa: E402
                        learn_certainty_equivalent, paper_camouflage, paper_gamma, simulate)
from arrl_torch.attacks import attack_gramians, train_stealthy_attack  # noqa: E402
from arrl_torch.defences import (CamouflageDefence, MovingTargetDefence, NoDefence, WatermarkDefence,  # noqa: E402
                                 threshold_at)
from arrl_torch.identify import identify_ls  # noqa: E402
from arrl_torch.metrics import attack_cost, attacker_id_error, detection_time  # noqa: E402
from arrl_torch.noise import measure  # noqa: E402
from arrl_torch.operation import CovertAttack, ReplayAttack, discretize, simulate_operation  # noqa: E402
from arrl_torch.signals import AttackSignal, FourierAttack, paper_f  # noqa: E402
from arrl_torch.sweep import Grid, SerialBackend, Sweep, run_sweep  # noqa: E402

SYSTEMS = ("consensus", "kundur")
DEFENCES = ("none", "arrl", "watermarking", "mtd")
ATTACKS = ("covert", "replay", "stealthy")
TIMELINE = {"consensus": dict(T_attack=10.0, T_end=14.0), "kundur": dict(T_attack=20.0, T_end=30.0)}
# --quick (a smoke run): half the operation on consensus (attack 6-8 s; the replay records 4-6 s), so the
# per-step operation loop and the detectors run 600 steps a cell instead of 1,200. Kundur as in the full run.
TIMELINE_QUICK = {"consensus": dict(T_attack=6.0, T_end=8.0), "kundur": TIMELINE["kundur"]}
CE_RTOL = 1e-8               # acceptance: certainty-equivalent K against control.lqr, noise-free data
REPLAY_DETECTION = 0.95      # acceptance: watermarking detects the replay on consensus at 1 % false alarms
CE_NOISE_LEVELS = (1e-4, 1e-3, 1e-2)
SENSOR_DT = 1e-3             # CE-vs-ADP: the sensor samples at 1 kHz (the noise study's set-up)


def parse_args(argv=None):
    p = make_parser(__doc__.splitlines()[0], default_out="results/defences")
    p.add_argument("--noise-level", type=float, default=1e-3,
                   help="sensor noise std per state relative to its exploration RMS (default 1e-3)")
    p.add_argument("--false-alarm", type=float, default=0.01, help="per-run false-alarm rate (default 0.01)")
    p.add_argument("--window", type=int, default=50, help="chi-square window in samples (default 50 = 0.5 s)")
    p.add_argument("--process-noise", type=float, default=0.0,
                   help="per-step process noise std relative to the sensor noise std (default 0: sensor noise only)")
    p.add_argument("--systems", nargs="+", choices=SYSTEMS, default=None,
                   help="systems to benchmark (default both; --quick: consensus)")
    p.add_argument("--watermark-ratio", type=float, default=1.0,
                   help="watermark std times ||Bd||_2 over the mean sensor noise std (default 1)")
    return p.parse_args(argv)


def config_for(args) -> dict:
    q = bool(args.quick)
    # The quick timeline is a config entry of its own; the full run's config has none (its JSON, which seeds
    # the sweep's cells, stays as it was) and uses TIMELINE.
    return dict(**(dict(timeline=TIMELINE_QUICK) if q else {}),
                quick=q, seed=args.seed, noise_level=args.noise_level, false_alarm=args.false_alarm,
                window=args.window, watermark_ratio=args.watermark_ratio, process_noise=args.process_noise,
                systems=list(args.systems) if args.systems else (["consensus"] if q else list(SYSTEMS)),
                calibration_runs=100 if q else 1000, test_runs=40 if q else 400,
                substeps=5 if q else 20, ce_samples=1000 if q else 2000, stealthy_steps=200 if q else 1500,
                n_harmonics=3,
                mtd=dict(n_aux=4, rho=0.9, coupling=1.0, hold=10),
                ce_draws=10 if q else 50, ce_levels=list(CE_NOISE_LEVELS[1:2] if q else CE_NOISE_LEVELS))


def timeline(cfg: dict, system_name: str) -> dict:
    """``{"T_attack", "T_end"}`` of one system: the config's own timeline (--quick) or TIMELINE."""
    return cfg.get("timeline", TIMELINE)[system_name]


# ----------------------------------------------------------------------------------------------- systems
def _consensus(cfg):
    system, st = consensus_network("table")
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), amplitude=1.0, seed=cfg["seed"])
    return dict(system=system, A=system.A, B=system.B, Q=st["Q"], R=st["R"], K0=st["K0"], x0=st["x0"], dt=st["dt"],
                n_samples=st["n_samples"], K_explore=None, probe=probe, camouflage=paper_camouflage(6),
                gamma=paper_gamma(), attack_amplitude=5.0)


def _kundur(cfg):
    from arrl_torch import LinearSystem
    from arrl_torch.systems.kundur import KundurGrid
    grid = KundurGrid()
    red = grid.reduced()
    A, B = red.A, red.B
    K0 = grid.stabilizing_gain(k_stab=20.0)
    probe = SumOfSines.random(4, n_sines=20, band=(2.0, 200.0), amplitude=1e-3, seed=cfg["seed"])
    return dict(system=LinearSystem(A, B), A=A, B=B, Q=grid.Q_paper(angle=100.0, speed=100.0, eq=1.0, efd=1.0),
                R=1e4 * torch.eye(4, dtype=A.dtype), K0=K0, x0=torch.zeros(A.shape[0], dtype=A.dtype), dt=0.01,
                n_samples=800, K_explore=K0, probe=probe, camouflage=ScalarCamouflage(paper_f, K0),
                gamma=paper_gamma() * float(torch.linalg.matrix_norm(K0, ord=2)), attack_amplitude=0.01)


def _rms(x):
    return torch.sqrt((x.detach() ** 2).mean(-2))


@functools.lru_cache(maxsize=4)
def setup(system_name: str, config: str) -> dict:
    """Everything a cell of one system shares: explorations, learned gains, models, attack signals."""
    cfg = json.loads(config)
    S = (_consensus if system_name == "consensus" else _kundur)(cfg)
    A, B, Q, R, dt = S["A"], S["B"], S["Q"], S["R"], S["dt"]
    n, m = B.shape
    S["K_star"] = torch.as_tensor(lqr_gain(A, B, Q, R, scipy=cfg["quick"]), dtype=A.dtype)
    kw = dict(dt=dt, n_samples=S["n_samples"], substeps=cfg["substeps"], probe=S["probe"], K=S["K_explore"])
    t_start = S["n_samples"] * dt
    designs = {}
    for label, cam in (("nominal", None), ("arrl", S["camouflage"])):
        traj = simulate(S["system"], S["x0"], camouflage=cam, gamma=S["gamma"] if cam is not None else None, **kw)
        data = interval_data(traj)
        res = learn(data, Q, R, S["K0"], algorithm="alg1" if cam is None else "reduced", tol=1e-12)
        eaves = identify_ls(data, input="recorded")
        designer = identify_ls(data, input="total")
        v = traj.u if traj.psi is None else traj.u + traj.psi
        designs[label] = dict(
            K=res.K.detach(), K_rel_error=float(torch.linalg.matrix_norm(res.K - S["K_star"]) /
                                                torch.linalg.matrix_norm(S["K_star"])),
            x_start=traj.x[-1].detach(), model=eaves, designer=discretize(designer.A, designer.B, dt),
            attacker_id_error=float(attacker_id_error(eaves.A, A)),
            exploration_cost=float(attack_cost(traj.t, traj.x, v, Q, R, (0.0, t_start))),
            ce=learn_certainty_equivalent(data, Q, R), x_rms=_rms(traj.x))
    S["designs"] = designs
    S["t_start"] = t_start
    tl = timeline(cfg, system_name)
    S["n_steps"] = int(round((tl["T_end"] - t_start) / dt))
    S["k_attack"] = int(round((tl["T_attack"] - t_start) / dt))
    S["record_start"] = S["k_attack"] - (S["n_steps"] + 1 - S["k_attack"])
    S["Ad"], S["Bd"] = discretize(A, B, dt)
    S["sigma"] = cfg["noise_level"] * designs["nominal"]["x_rms"]
    t = t_start + dt * torch.arange(S["n_steps"], dtype=A.dtype)
    sig = AttackSignal("sines", m, amplitude=S["attack_amplitude"], start=tl["T_attack"], seed=cfg["seed"] + 1)
    S["zeta_covert"] = torch.stack([sig(tk) for tk in t])                         # (T, m)
    E_att = float((S["zeta_covert"] ** 2).sum() * dt)
    T_w = tl["T_end"] - tl["T_attack"]
    eps = float((S["sigma"] ** 2).sum()) * T_w                  # the noise floor of the residual energy
    S["zeta_stealthy"] = {}
    for label, d in designs.items():
        Gr = attack_gramians(A, B, d["K"], d["model"].A, d["model"].B, Q, T_window=T_w,
                             n_harmonics=cfg["n_harmonics"], dt=dt)
        st = train_stealthy_attack(Gr.H_D, Gr.H_r, eps / E_att, steps=cfg["stealthy_steps"])
        fa = FourierAttack(st.c * math.sqrt(E_att), m, T_window=T_w, n_harmonics=cfg["n_harmonics"],
                           start=tl["T_attack"])
        S["zeta_stealthy"][label] = torch.stack([fa(tk) for tk in t])
    S["attack_energy"], S["residual_energy_budget"] = E_att, eps
    return S


def make_defence(name: str, S: dict, cfg: dict):
    if name == "none":
        return NoDefence()
    if name == "arrl":
        return CamouflageDefence(S["camouflage"], gamma=S["gamma"])
    if name == "watermarking":
        std = cfg["watermark_ratio"] * float(S["sigma"].mean()) / float(torch.linalg.matrix_norm(S["Bd"], ord=2))
        return WatermarkDefence.gaussian(S["B"].shape[1], std)
    mt = cfg["mtd"]
    return MovingTargetDefence(n_aux=mt["n_aux"], rho=mt["rho"], coupling=mt["coupling"], hold=mt["hold"],
                               sigma_aux=float(S["sigma"].mean()))


# ----------------------------------------------------------------------------------------------- one cell
def _detect(t, stat, thr, T_attack):
    d = detection_time(t, stat > thr, T_attack)
    hit = ~torch.isnan(d)
    return float(hit.double().mean()), (float(d[hit].median()) if bool(hit.any()) else None)


def cell(params: dict, seed: int) -> dict:
    """One (system, defence, attack): calibration, attack-free test runs and attacked runs (same draws)."""
    cfg = json.loads(params["config"])
    S = setup(params["system"], params["config"])
    defence = make_defence(params["defence"], S, cfg)
    design = S["designs"]["arrl" if params["defence"] == "arrl" else "nominal"]
    base = S["designs"]["nominal"]
    n, m = S["B"].shape
    T, dt = S["n_steps"], S["dt"]
    g = torch.Generator().manual_seed(int(seed) % (2 ** 63))
    Ad_hat, Bd_hat = design["designer"]
    sp = cfg["process_noise"] * S["sigma"]
    det = defence.detector(Ad_hat, Bd_hat, S["sigma"], window=cfg["window"], process_sigma=sp)
    common = dict(dt=dt, t_start=S["t_start"])

    def draws(runs):
        secret = defence.draw(runs, T, n=n, m=m, generator=g)
        v = torch.randn(runs, T + 1, n, generator=g, dtype=S["A"].dtype) * S["sigma"]
        p = torch.randn(runs, T, n, generator=g, dtype=S["A"].dtype) * sp if cfg["process_noise"] > 0 else None
        return secret, (v, p)

    def sim(secret, noise, attack=None, K=None, bare=False):
        extra = {} if bare else {k: val for k, val in secret.items() if k != "secret"}
        return simulate_operation(S["Ad"], S["Bd"], design["K"] if K is None else K, design["x_start"], T,
                                  noise=noise[0], process_noise=noise[1], attack=attack, **common, **extra)

    t0 = time.perf_counter()
    sec_c, v_c = draws(cfg["calibration_runs"])
    rec_c = sim(sec_c, v_c)
    stats_c = det.statistics(rec_c, sec_c["secret"])
    t = rec_c.t
    mask = t >= S["t_start"] + cfg["window"] * dt - 1e-9           # after the first full window
    thr = {k: threshold_at(s, mask, cfg["false_alarm"]) for k, s in stats_c.items()}
    sec, v = draws(cfg["test_runs"])
    rec_free = sim(sec, v)
    k_a = S["k_attack"]
    if params["attack"] == "replay":
        attack = ReplayAttack(S["zeta_covert"], k_a, S["record_start"])
    else:
        zeta = S["zeta_covert"] if params["attack"] == "covert" else \
            S["zeta_stealthy"]["arrl" if params["defence"] == "arrl" else "nominal"]
        attack = CovertAttack(*discretize(design["model"].A, design["model"].B, dt), zeta, k_a)
    rec_att = sim(sec, v, attack)
    stats_free = det.statistics(rec_free, sec["secret"])
    stats_att = det.statistics(rec_att, sec["secret"])
    T_attack = timeline(cfg, params["system"])["T_attack"]
    out = {}
    for key in stats_att:
        pd, delay = _detect(t, stats_att[key], thr[key], T_attack)
        fa = float((torch.where(mask, stats_free[key], torch.zeros_like(stats_free[key])) > thr[key]).any(-1)
                   .double().mean())
        suffix = "" if key == "chi2" else f"_{key}"
        out.update({f"detection_probability{suffix}": pd, f"false_alarm_rate{suffix}": fa,
                    f"median_delay_s{suffix}": delay, f"threshold{suffix}": thr[key]})
    # extra cost: the defended attack-free loop against the undefended one (Algorithm 1's gain, same start
    # and noise), operation window; exploration: the camouflaged exploration against the plain one
    J_base = sim(sec, v, K=base["K"], bare=True).cost(S["Q"], S["R"])
    J_def = rec_free.cost(S["Q"], S["R"])
    out["extra_cost_operation"] = float((J_def / J_base - 1).mean())
    # the attack's damage: extra state cost sum x'Qx dt over the attack window, attacked minus attack-free
    w_att = (T_attack, timeline(cfg, params["system"])["T_end"] + 1.0)
    J_sa = rec_att.cost(S["Q"], torch.zeros_like(S["R"]), w_att)
    J_sf = rec_free.cost(S["Q"], torch.zeros_like(S["R"]), w_att)
    out["attack_damage"] = float((J_sa - J_sf).median())
    out["extra_cost_exploration"] = design["exploration_cost"] / base["exploration_cost"] - 1
    out["attacker_id_error"] = design["attacker_id_error"]
    out["K_rel_error"] = design["K_rel_error"]
    out["runs"] = cfg["test_runs"]
    out["calibration_runs"] = cfg["calibration_runs"]
    out["elapsed_s"] = time.perf_counter() - t0
    return out


# ----------------------------------------------------------------------------------------------- CE vs ADP
def ce_vs_adp(cfg, progress) -> list:
    """Relative K error of the certainty-equivalent learner and of ADP (Algorithm 1 / reduced ARRL) on the
    same noisy consensus data, ``ce_draws`` draws per noise level."""
    system, st = consensus_network("table")
    A, B, Q, R, K0 = system.A, system.B, st["Q"], st["R"], st["K0"]
    K_ref = torch.as_tensor(lqr_gain(A, B, Q, R, scipy=cfg["quick"]))
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), amplitude=1.0, seed=cfg["seed"])
    rows = []
    for design, cam in (("nominal", None), ("arrl", paper_camouflage(6))):
        traj = simulate(system, st["x0"], dt=SENSOR_DT, n_samples=cfg["ce_samples"], substeps=1, probe=probe,
                        camouflage=cam)
        for level in cfg["ce_levels"]:
            progress(f"CE vs ADP: {design}, noise {level:g}, {cfg['ce_draws']} draws")
            mt = measure(traj, sigma_rel=level, draws=cfg["ce_draws"], seed=cfg["seed"] + 7, camouflage=cam)
            data = interval_data(mt, samples_per_interval=10)
            errs = {}
            for learner in ("ce", "adp"):
                t0 = time.perf_counter()
                try:
                    if learner == "ce":
                        K = learn_certainty_equivalent(data, Q, R).K
                    else:
                        K = learn(data, Q, R, K0, algorithm="alg1" if cam is None else "reduced",
                                  check_stability=False, estimate_error=False).K
                    e = (torch.linalg.matrix_norm(K - K_ref) / torch.linalg.matrix_norm(K_ref)).detach()
                    e = torch.where(torch.isfinite(e), e, torch.full_like(e, math.inf)).numpy()
                    fail = None
                except ArrlError as exc:
                    e, fail = np.full(cfg["ce_draws"], math.inf), f"{type(exc).__name__}: {exc}"[:300]
                errs[learner] = dict(median_rel_error=float(np.median(e)), p90_rel_error=float(np.quantile(e, 0.9)),
                                     time_s=time.perf_counter() - t0, failure=fail)
            rows.append(dict(design=design, sigma_rel=level, draws=cfg["ce_draws"], intervals=data.L,
                             ce=errs["ce"], adp=errs["adp"],
                             ce_over_adp=errs["ce"]["median_rel_error"] / errs["adp"]["median_rel_error"]
                             if errs["adp"]["median_rel_error"] > 0 else None))
    return rows


# ----------------------------------------------------------------------------------------------- outputs
TABLE_KEYS = ("system", "defence", "attack", "detection_probability", "false_alarm_rate", "median_delay_s",
              "attacker_id_error", "extra_cost_exploration", "extra_cost_operation", "K_rel_error")
MD_KEYS = TABLE_KEYS + ("attack_damage",)


def _fmt(v, spec=".3g"):
    return "-" if v is None else (f"{v:{spec}}" if isinstance(v, float) else str(v))


def table_md(rows, cfg) -> str:
    head = ("| system | defence | attack | P_detect | false alarms | median delay (s) | attacker id error | "
            "extra cost expl. | extra cost oper. | K error | attack damage |")
    lines = [f"Detection at a {cfg['false_alarm']:.0%} per-run false-alarm rate (thresholds from "
             f"{cfg['calibration_runs']} attack-free runs; {cfg['test_runs']} test runs per cell; sensor noise "
             f"{cfg['noise_level']:g} x state RMS). Extra costs are relative (0.01 = 1 %); attack damage is the extra "
             f"state cost int x'Qx over the attack window (median over runs).", "", head,
             "|" + "---|" * 11]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(k)) for k in MD_KEYS) + " |")
    wm = [r for r in rows if r["defence"] == "watermarking"]
    if wm:
        lines += ["", "Watermarking, correlation test (Satchidanandan & Kumar): "
                  + "; ".join(f"{r['system']}/{r['attack']} P_detect {_fmt(r.get('detection_probability_correlation'))}"
                              for r in wm)]
    return "\n".join(lines) + "\n"


def report_md(res, cfg) -> str:
    """report.md: the table, the figure, the certainty-equivalent comparison and the acceptance checks."""
    out = ["# Defence benchmark", "", "Theory and threat model: docs/theory.md, section 13.", "", "## Table", "",
           table_md(res["table"], cfg), "## Figures", "",
           "`detection_vs_cost.png`: detection probability at 1 % false alarms against the extra control cost, "
           "one star per defence (mean over the attacks), small markers per attack.", "",
           "## Certainty equivalence against ADP (consensus, same data)", "",
           f"Noise-free: certainty-equivalent K vs control.lqr {res['ce_rel_error']:.2e} (camouflaged, total input), "
           f"{res['ce_rel_error_nominal']:.2e} (nominal).", "",
           "| design | relative noise | draws | intervals | CE median | CE p90 | ADP median | ADP p90 | CE time (s) | "
           "ADP time (s) |", "|" + "---|" * 10]
    for r in res["ce_vs_adp"]:
        out.append(f"| {r['design']} | {r['sigma_rel']:g} | {r['draws']} | {r['intervals']} | "
                   f"{_fmt(r['ce']['median_rel_error'])} | {_fmt(r['ce']['p90_rel_error'])} | "
                   f"{_fmt(r['adp']['median_rel_error'])} | {_fmt(r['adp']['p90_rel_error'])} | "
                   f"{r['ce']['time_s']:.2f} | {r['adp']['time_s']:.2f} |")
    out += ["", "ADP is Algorithm 1 on the nominal design and the reduced ARRL on the camouflaged one.", "",
            "## Acceptance checks", ""]
    for k, c in res["acceptance_checks"].items():
        out.append(f"* {k}: {'pass' if c['passed'] else 'FAIL'} ({c['detail']})")
    return "\n".join(out) + "\n"


def figure(out, rows):
    plt = pyplot()
    systems = [name for name in SYSTEMS if any(r["system"] == name for r in rows)]
    fig, axes = plt.subplots(1, len(systems), figsize=(6 * len(systems), 4.5), squeeze=False)
    marks = {"covert": "o", "replay": "s", "stealthy": "^"}
    colours = {"none": "tab:gray", "arrl": "tab:blue", "watermarking": "tab:orange", "mtd": "tab:green"}
    for ax, sysname in zip(axes[0], systems):
        for dname in DEFENCES:
            rs = [r for r in rows if r["system"] == sysname and r["defence"] == dname]
            if not rs:
                continue
            x = rs[0]["extra_cost_exploration"] + rs[0]["extra_cost_operation"]
            for r in rs:
                ax.scatter([x], [r["detection_probability"]], marker=marks[r["attack"]], color=colours[dname],
                           s=25, alpha=0.6)
            y = float(np.mean([r["detection_probability"] for r in rs]))
            ax.scatter([x], [y], marker="*", s=160, color=colours[dname], label=dname, edgecolor="k", zorder=3)
            ax.annotate(dname, (x, y), textcoords="offset points", xytext=(6, 6), fontsize=8)
        ax.set_xscale("symlog", linthresh=1e-5)
        ax.set_xticks([-1.0, -1e-2, -1e-4, 0.0, 1e-4, 1e-2, 1.0])
        ax.set_xlim(-1.0, 1.0)
        ax.set_xlabel("extra control cost, exploration + operation (relative, symlog)")
        ax.set_ylabel("detection probability at 1 % false alarms")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(sysname)
        ax.grid(alpha=0.3)
    axes[0][-1].legend(title="star: mean over attacks\no covert, s replay, ^ stealthy", fontsize=7,
                       title_fontsize=7, loc="lower right")
    tight_layout(fig)
    path = out / "detection_vs_cost.png"
    fig.savefig(path, dpi=120, **PNG_OPTIONS)
    plt.close(fig)
    return path.name


def acceptance(res) -> dict:
    ce = max(res["ce_rel_error"], res["ce_rel_error_nominal"])
    checks = {"ce_exact": check(ce < CE_RTOL, f"certainty-equivalent K vs control.lqr on noise-free consensus "
                                f"data: camouflaged {res['ce_rel_error']:.2e}, nominal "
                                f"{res['ce_rel_error_nominal']:.2e}, "
                                f"required < {CE_RTOL:g}")}
    wm = [r for r in res["table"] if r["system"] == "consensus" and r["defence"] == "watermarking"
          and r["attack"] == "replay"]
    if wm:
        r = wm[0]
        checks["watermark_detects_replay"] = check(
            r["detection_probability"] >= REPLAY_DETECTION,
            f"watermarking vs replay on consensus: detection probability {r['detection_probability']:.3f} at "
            f"false-alarm rate {r['false_alarm_rate']:.3f} (threshold set at {res['config']['false_alarm']:g}), "
            f"required >= {REPLAY_DETECTION}; extra operation cost {r['extra_cost_operation']:.2%}")
    return checks


def main(argv=None):
    args = parse_args(argv)
    set_threads(args.threads)
    keep_freed_memory()
    progress = Progress()
    cfg = config_for(args)
    out = prepare_out(args.out)
    config = json.dumps(cfg, sort_keys=True)
    res = {"config": cfg}
    progress("set-up: explorations, learning, eavesdropper models, stealthy attacks (consensus)")
    S = setup("consensus", config)
    K_star = S["K_star"]
    rel = lambda K: float(torch.linalg.matrix_norm(K - K_star) / torch.linalg.matrix_norm(K_star))  # noqa: E731
    res["ce_rel_error"] = rel(S["designs"]["arrl"]["ce"].K)
    res["ce_rel_error_nominal"] = rel(S["designs"]["nominal"]["ce"].K)
    res["ce_K_error_estimate"] = float(S["designs"]["arrl"]["ce"].K_error_estimate)
    grid = Grid.product(system=cfg["systems"], defence=list(DEFENCES), attack=list(ATTACKS), config=[config])
    sweep = Sweep("defences", grid, cell=cell, root_seed=cfg["seed"], version="1", volatile=("elapsed_s",))
    progress(f"sweep: {len(cfg['systems']) * len(DEFENCES) * len(ATTACKS)} cells (a system's set-up on its first cell)")
    result = run_sweep(sweep, out / "sweep", backend=SerialBackend(threads=args.threads), progress=False)
    if result.failures:
        for f in result.failures:
            progress(f"cell failed: {f['system']}/{f['defence']}/{f['attack']}: {f['error_type']}: "
                     f"{f['error_message'][:200]}")
    rows = []
    for r in result.rows:
        row = {k: r.get(k) for k in TABLE_KEYS}
        row.update({k: v for k, v in r.items() if k not in row and k not in ("config", "seed")})
        rows.append(row)
    res["table"] = rows
    res["sweep_failures"] = [{k: f.get(k) for k in ("system", "defence", "attack", "error_type", "error_message")}
                             for f in result.failures]
    res["systems"] = {}
    for name in cfg["systems"]:
        Sx = setup(name, config)
        res["systems"][name] = dict(attack_energy=Sx["attack_energy"],
                                    residual_energy_budget=Sx["residual_energy_budget"],
                                    sigma=Sx["sigma"], T_attack=timeline(cfg, name)["T_attack"],
                                    T_end=timeline(cfg, name)["T_end"], t_start=Sx["t_start"],
                                    ce_rel_error={d: rel_k(Sx, d) for d in Sx["designs"]})
    res["ce_vs_adp"] = ce_vs_adp(cfg, progress)
    res["figures"] = [figure(out, rows)]
    res["acceptance_checks"] = acceptance(res)
    write_text(out / "report.md", report_md(res, cfg))
    res["runtime_s"] = progress.elapsed()
    res["provenance"] = provenance()
    write_json(out / "results.json", res)
    progress(f"wrote {out / 'results.json'}, {out / 'report.md'}, {out / res['figures'][0]}")
    return res


def rel_k(S, design) -> float:
    K = S["designs"][design]["ce"].K
    return float(torch.linalg.matrix_norm(K - S["K_star"]) / torch.linalg.matrix_norm(S["K_star"]))


if __name__ == "__main__":
    run(main, "defences")
