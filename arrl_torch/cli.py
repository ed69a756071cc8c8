"""Command line: learn a gain (or identify a model) from a recorded exploration.

    python -m arrl_torch learn DATA --Q Q.npy --R R.npy [--K0 K0.npy] [--algorithm reduced]
                               [--quadrature spline] [--input-hold continuous] --out DIR
    python -m arrl_torch identify DATA [--quadrature spline] [--input-hold continuous] --out DIR

``DATA`` is an ``.npz`` with the arrays ``t, x, u`` (and ``psi``) or a CSV with a header row, a time column
and a column per signal component (``x0, x1, ..., u0, ..., psi0, ...``); the names are mapped by options.
``learn`` writes ``DIR/result.json`` (the gain, its error estimate, rank, condition number, iterations,
convergence and the warnings raised); ``identify`` writes the eavesdropper's least-squares model (it sees
``x`` and ``u`` only) to ``DIR/model.json``. Exit status 0 on success, 2 on an error (message on stderr).
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import warnings
from typing import Optional

import numpy as np
import torch

from .errors import ArrlError, ParameterError, ShapeError

__all__ = ["main", "build_parser"]

_MATRIX_HELP = ("a .npy, .csv or .txt file holding the matrix, or a number c for c * I")


def _matrix(spec: str, size: tuple, name: str, *, dtype: torch.dtype, device) -> torch.Tensor:
    """A matrix from a file (.npy, or text for np.loadtxt with commas or blanks) or ``c`` meaning ``c * I``.

    The file is read on the host; the matrix is built with the recording's ``dtype`` and on its ``device``
    (given explicitly: the command line loads its recording from a file, so both are the CPU's today)."""
    try:
        c = float(spec)
    except ValueError:
        c = None
    if c is not None:
        if size[0] != size[1] and c != 0:
            raise ParameterError(f"--{name} {spec}: a number means {spec} * I, which needs a square matrix; "
                                 f"{name} is {size[0]} x {size[1]}: give a file")
        return c * torch.eye(*size, dtype=dtype, device=device)
    path = pathlib.Path(spec)
    if not path.exists():
        raise ParameterError(f"--{name} {spec}: no such file (expected {_MATRIX_HELP})")
    if path.suffix.lower() == ".npy":
        a = np.load(path, allow_pickle=False)
    else:
        text = path.read_text().replace(",", " ")
        a = np.loadtxt(text.splitlines(), ndmin=2)
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 0 and size[0] == size[1]:
        a = float(a) * np.eye(size[0])
    elif a.ndim == 1 and size[0] == size[1] and a.shape[0] == size[0]:
        a = np.diag(a)
    if a.shape != size:
        raise ShapeError(f"--{name} {spec}: expected a {size[0]} x {size[1]} matrix for this record, got shape "
                         f"{a.shape}")
    return torch.as_tensor(a, dtype=dtype, device=device)


def _columns(arg: Optional[str]):
    """``"x"`` (a prefix or one column) or ``"a,b,c"`` (a list)."""
    if arg is None:
        return None
    parts = [p.strip() for p in arg.split(",") if p.strip()]
    return parts[0] if len(parts) == 1 else parts


def _add_data_options(p: argparse.ArgumentParser) -> None:
    from .recorded import INPUT_HOLDS, QUADRATURES
    p.add_argument("data", type=pathlib.Path, help="recorded exploration: .npz (arrays t, x, u[, psi]) or CSV")
    g = p.add_argument_group("column names (CSV columns or .npz keys)")
    g.add_argument("--time-column", default="t", help="time column / key (default t)")
    g.add_argument("--x-columns", default="x", help="state: a prefix (x -> x0, x1, ...) or a comma-separated "
                                                    "list (default x)")
    g.add_argument("--u-columns", default="u", help="recorded control: prefix or list (default u)")
    g.add_argument("--psi-columns", default=None, help="camouflage record: prefix or list (default: psi if present)")
    g.add_argument("--no-psi", action="store_true", help="ignore any camouflage record")
    q = p.add_argument_group("quadrature between the samples")
    q.add_argument("--quadrature", choices=QUADRATURES, default="spline",
                   help="trapezoid (order 2), simpson (4), spline (cubic, 4, default), quintic (6), robust "
                        "(spline integrals, noise-robust end-point regression)")
    q.add_argument("--input-hold", choices=INPUT_HOLDS, default="continuous",
                   help="what the input did between samples: continuous (smooth, default), linear (first-order "
                        "hold, as python-control's forced_response), zoh (sample and hold)")
    q.add_argument("--psi-hold", choices=INPUT_HOLDS, default="continuous", help="the same for the camouflage")
    q.add_argument("--samples-per-interval", type=int, default=None,
                   help="sample spans per learning interval (default: about 0.01 s worth, at least 1)")
    q.add_argument("--skip", type=int, default=0, help="samples dropped at the start (default 0)")
    p.add_argument("--out", type=pathlib.Path, required=True, help="output directory")


def build_parser() -> argparse.ArgumentParser:
    from .learn import ALGORITHMS
    parser = argparse.ArgumentParser(
        prog="python -m arrl_torch",
        description="Learn an LQR gain from a recorded exploration (off-policy ADP, Algorithm 1 / 2 or the "
                    "reduced ARRL), with an error estimate of the gain; or fit the eavesdropper's model.",
        epilog="Example: python -m arrl_torch learn run.csv --Q 10 --R 1 --K0 0.1 --input-hold linear --out "
               "result/. See 'python -m arrl_torch learn --help' and docs/recorded_data.md.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    lp = sub.add_parser("learn", help="learn the gain K from a recording; writes DIR/result.json",
                        description="Learn the LQR gain u = -K x from a recorded exploration (samples of x, u "
                                    "and optionally the camouflage psi) by data-driven policy iteration. The "
                                    "interval integrals are formed by quadrature between the samples; the K "
                                    "error estimate compares with the same quadrature at half the rate. "
                                    "Writes DIR/result.json.")
    _add_data_options(lp)
    w = lp.add_argument_group("learning")
    w.add_argument("--Q", required=True, help=f"state weight (n x n): {_MATRIX_HELP}")
    w.add_argument("--R", required=True, help=f"input weight (m x m): {_MATRIX_HELP}")
    w.add_argument("--K0", default=None, help=f"stabilising initial gain (m x n): {_MATRIX_HELP} (default 0, "
                                              f"valid for a stable plant only)")
    w.add_argument("--algorithm", choices=ALGORITHMS, default=None,
                   help="alg1 (Algorithm 1, ignores psi), alg2 (Algorithm 2), reduced (the reduced ARRL); "
                        "default reduced with a camouflage record, alg1 without")
    w.add_argument("--accuracy", type=float, default=None,
                   help="wanted relative K accuracy: warn (and say which sampling rate would do) if the "
                        "estimate exceeds it")
    w.add_argument("--no-estimate", action="store_true", help="skip the K error estimate")
    w.add_argument("--tol", type=float, default=1e-10, help="policy-iteration tolerance (default 1e-10)")
    w.add_argument("--max-iter", type=int, default=50, help="maximum policy iterations (default 50)")
    ip = sub.add_parser("identify", help="the eavesdropper's least-squares model (A, B) from x and u; writes "
                                         "DIR/model.json",
                        description="Fit dx = A int x + B int u over the intervals (the eavesdropper, who sees x "
                                    "and the recorded control u, never psi). Writes DIR/model.json.")
    _add_data_options(ip)
    return parser


def _load(args):
    from .io import load_recording
    psi = None if args.no_psi else (_columns(args.psi_columns) if args.psi_columns else "psi")
    return load_recording(args.data, t=args.time_column, x=_columns(args.x_columns), u=_columns(args.u_columns),
                          psi=psi)


def _spi(args, rec) -> int:
    if args.samples_per_interval is not None:
        return args.samples_per_interval
    dt = float((rec.t[-1] - rec.t[0]) / (rec.t.numel() - 1))
    return max(1, int(round(0.01 / dt)))


def _tolist(z):
    if z is None:
        return None
    if isinstance(z, torch.Tensor):
        z = z.detach().cpu().numpy()
    if isinstance(z, np.ndarray):
        return z.tolist()
    if isinstance(z, float) and not math.isfinite(z):
        return None
    return z


def _write(out: pathlib.Path, name: str, obj: dict) -> pathlib.Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    path.write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n")
    return path


def _cmd_learn(args) -> int:
    from .recorded import learn_recorded
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rec = _load(args)
        n, m = rec.x.shape[-1], rec.u.shape[-1]
        on = dict(dtype=rec.x.dtype, device=rec.x.device)                # the recording's (read from a file)
        Q = _matrix(args.Q, (n, n), "Q", **on)
        R = _matrix(args.R, (m, m), "R", **on)
        K0 = _matrix(args.K0, (m, n), "K0", **on) if args.K0 is not None else None
        algorithm = args.algorithm or ("reduced" if rec.psi is not None else "alg1")
        if algorithm != "alg1" and rec.psi is None:
            raise ParameterError(f"--algorithm {algorithm}: the recording has no camouflage record psi "
                                 f"(columns/keys {args.psi_columns or 'psi*'}); use --algorithm alg1")
        k = _spi(args, rec)
        res = learn_recorded(rec.t, rec.x, rec.u, rec.psi, Q=Q, R=R, K0=K0, algorithm=algorithm,
                             accuracy=args.accuracy, error_estimate=not args.no_estimate, samples_per_interval=k,
                             skip=args.skip, quadrature=args.quadrature, input_hold=args.input_hold,
                             psi_hold=args.psi_hold, tol=args.tol, max_iter=args.max_iter)
    lr = res.result
    est = res.K_error
    result = {
        "K": _tolist(lr.K), "P": _tolist(lr.P),
        "K_error_estimate": None if est is None else {
            "relative": float(est.relative.max()), "absolute": float(est.absolute.max()),
            "components": est.components},
        "rank": lr.rank, "required_rank": lr.required_rank, "cond": _tolist(lr.cond),
        "iterations": lr.iterations, "converged": bool(lr.converged), "residual": float(lr.residual.max()),
        "algorithm": algorithm, "quadrature": res.quadrature, "input_hold": res.input_hold,
        "psi_hold": args.psi_hold, "order": res.order, "rate_hz": res.rate_hz, "accuracy": res.accuracy,
        "required_rate_hz": res.required_rate_hz, "samples": int(rec.t.numel()), "samples_per_interval": k,
        "intervals": res.data.L, "interval_s": res.data.T, "n": n, "m": m, "camouflage_record": rec.psi is not None,
        "data": str(args.data), "columns": rec.columns,
        "warnings": [{"category": w.category.__name__, "message": str(w.message)} for w in caught],
    }
    path = _write(args.out, "result.json", result)
    e = result["K_error_estimate"]
    print(f"learned K ({m} x {n}) with {algorithm} from {result['intervals']} intervals of {res.data.T:.4g} s "
          f"({res.rate_hz:.4g} Hz, {res.quadrature}, input {res.input_hold}); rank {lr.rank}/{lr.required_rank}, "
          f"{lr.iterations} iterations, converged {lr.converged}"
          + (f"; relative K error estimate {e['relative']:.2e}" if e else "") + f"; wrote {path}")
    for w in caught:
        print(f"warning: {w.category.__name__}: {w.message}", file=sys.stderr)
    return 0


def _cmd_identify(args) -> int:
    from .attack import identify_ls
    from .recorded import recorded_data
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rec = _load(args)
        k = _spi(args, rec)
        data = recorded_data(rec.t, rec.x, rec.u, None, samples_per_interval=k, skip=args.skip,
                             quadrature=args.quadrature, input_hold=args.input_hold)
        model = identify_ls(data)
    out = {"A": _tolist(model.A), "B": _tolist(model.B), "residual": float(model.residual.max()),
           "kind": model.kind, "quadrature": args.quadrature, "input_hold": args.input_hold,
           "intervals": data.L, "interval_s": data.T, "data": str(args.data), "columns": rec.columns,
           "warnings": [{"category": w.category.__name__, "message": str(w.message)} for w in caught]}
    path = _write(args.out, "model.json", out)
    print(f"identified A ({data.n} x {data.n}), B ({data.n} x {data.m}) from {data.L} intervals, relative residual "
          f"{out['residual']:.2e}; wrote {path}")
    return 0


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return {"learn": _cmd_learn, "identify": _cmd_identify}[args.command](args)
    except (ArrlError, OSError) as exc:
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
