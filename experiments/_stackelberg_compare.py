"""The four game solvers of arrl_torch.design.stackelberg from one start, on one system (docs/theory.md, section 14).

    python experiments/_stackelberg_compare.py --system consensus --rounds 15 --out results/stackelberg_consensus.json

Writes ``{method: {gap_history, damage_history, stationarity_history (Goldstein, the stopping rule's measure),
stationarity_point_history (the norm at the point alone), settled, stop_reason, seconds, log}}`` and each method's
final parameters to ``OUT.<method>.pt``; used for the comparison in docs/theory.md, section 14 (experiments/camouflage_design.py plays the Stackelberg game only).
Every method projects the designer on the admissible supports (the abscissa cap of the alternative plants).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from camouflage_design import coupling_mask, design_problem  # noqa: E402

from arrl_torch.design.stackelberg import GAME_METHODS, play_stackelberg, secret_builder  # noqa: E402

DT64 = dict(dtype=torch.float64)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--system", choices=("consensus", "kundur"), default="consensus")
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--pairs", type=int, default=1, help="secret draws: +-C for this many random C")
    p.add_argument("--br-steps", type=int, default=5)
    p.add_argument("--lr", type=float, default=0.05)
    p.add_argument("--methods", nargs="*", default=list(GAME_METHODS))
    p.add_argument("--attack-dt", type=float, default=None, help="attack-window step of the class values "
                   "(default the problem's; 0.1 is the quick consensus setting)")
    p.add_argument("--no-cap", action="store_true", help="no abscissa cap on the support")
    p.add_argument("--out", default="results/stackelberg_compare.json")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    P = design_problem(a.system, eps=1e-3 if a.system == "consensus" else 1.0, substeps=2)
    mask = coupling_mask(P)
    g = torch.Generator().manual_seed(7)
    C = torch.randn(a.pairs, P.m, P.n, generator=g, **DT64) * mask
    H = 0.1 * torch.randn(P.m, P.n, 4, generator=g, **DT64) * mask[..., None]
    out = {}
    for m in a.methods:
        r = play_stackelberg(P, secret_builder(P, mask), [torch.cat([C, -C]), H.clone()], method=m, rounds=a.rounds,
                             lr=a.lr, br_steps=a.br_steps, attack_dt=a.attack_dt, cap=None if a.no_cap else "default",
                             log=lambda s: print(s, flush=True))
        out[m] = dict(gap_history=r.gap_history, damage_history=r.damage_history,
                      stationarity_history=r.stationarity_history, stale_gap_history=r.stale_gap_history,
                      stationarity_point_history=[z.get("stationarity_point") for z in r.log],
                      settled=r.settled, stop_reason=r.stop_reason,
                      cap=r.cap, seconds=r.seconds, log=r.log)
        print(f"{m}: settled {r.settled} ({r.stop_reason}), {len(r.log) - 1} steps, {r.seconds:.0f} s", flush=True)
        torch.save(dict(params=r.params, guess=r.guess), pathlib.Path(a.out).with_suffix(f".{m}.pt"))
        pathlib.Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(a.out).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
