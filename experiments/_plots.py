"""One plotting style for every study: labelled axes with units, one colour per design, consistent legends,
figures written atomically with a caption for the report.

    from _plots import Figures, style, DESIGN_COLORS
    figs = Figures(out_dir)
    fig, ax = figs.new()
    ...
    figs.save(fig, "name.png", "caption for the report")
    figs.captions    # {"name.png": "caption", ...}
"""
from __future__ import annotations

import pathlib

import numpy as np
import torch
from matplotlib.ticker import MaxNLocator, NullFormatter

from _common import atomic_path, pyplot

__all__ = ["style", "tight_layout", "share_mathtext_cache", "Figures", "DESIGN_COLORS", "DESIGN_LABELS", "DIMENSIONLESS", "MAX_POINTS", "PNG_OPTIONS", "thin_stride", "thinned", "thinned_markers",
           "mark_events", "integer_axis", "positive", "convergence", "detector_panels"]

DESIGN_COLORS = {"nominal": "C0", "arrl": "C3"}
DESIGN_LABELS = {"nominal": "nominal", "arrl": "ARRL"}
DIMENSIONLESS = "(dimensionless)"
# Samples drawn per line at most: a panel is a few hundred to a thousand pixels wide, so a smooth trace of more
# samples looks the same with every k-th of them (and drawing 16,000-sample lines costs seconds per figure).
MAX_POINTS = 2000
# savefig options of every PNG: zlib level 1 instead of 6 writes the same pixels about 30 % faster (files about
# 20 % larger; PNG is lossless at every level).
PNG_OPTIONS = {"pil_kwargs": {"compress_level": 1}}


def style():
    """``matplotlib.pyplot`` (Agg) with the studies' common rc settings."""
    plt = pyplot()
    plt.rcParams.update({"font.size": 9, "axes.titlesize": 9, "axes.labelsize": 9, "legend.fontsize": 7,
                         "xtick.labelsize": 8, "ytick.labelsize": 8, "axes.grid": True, "grid.alpha": 0.3,
                         "grid.linewidth": 0.5, "lines.linewidth": 1.0, "legend.framealpha": 0.9,
                         "figure.dpi": 130, "savefig.dpi": 130})
    return plt


def share_mathtext_cache() -> bool:
    """One cache of parsed mathtext (the ``10^k`` tick labels of log axes, ``$...$`` labels) for all figures.

    matplotlib caches a parsed expression per renderer (``MathTextParser._parse_cached`` is an
    ``lru_cache`` method, keyed on the parser, and every figure's Agg renderer has its own parser), so each
    figure parses its tick labels again with pyparsing: about a quarter of the CPU of writing the studies'
    figures. The parse depends only on the parser's output type and the cache's key (expression, dpi, font
    properties, antialiasing, hinting flags), so a cache shared by the parsers returns what each would have
    computed: the same pixels (the same PNG bytes). Installed once per process; returns whether it is (False
    when this matplotlib has no such method: nothing is changed then)."""
    import functools
    from matplotlib import mathtext
    cls = mathtext.MathTextParser
    if getattr(cls, "_arrl_shared_cache", False):
        return True
    original = getattr(cls, "_parse_cached", None)
    parse = getattr(original, "__wrapped__", None)
    if parse is None:
        return False
    parsers = {}

    @functools.lru_cache(1024)
    def shared(output_type, s, dpi, prop, antialiased, load_glyph_flags):
        return parse(parsers[output_type], s, dpi, prop, antialiased, load_glyph_flags)

    def _parse_cached(self, s, dpi, prop, antialiased, load_glyph_flags):
        parsers.setdefault(self._output_type, self)
        return shared(self._output_type, s, dpi, prop, antialiased, load_glyph_flags)

    cls._arrl_unshared_parse_cached = original      # matplotlib's own (for a test that compares the two)
    cls._parse_cached = _parse_cached
    cls._arrl_shared_cache = True
    return True


def tight_layout(fig) -> None:
    """``fig.tight_layout()``, leaving the figure without a layout engine.

    ``Figure.tight_layout`` leaves a placeholder engine behind, and ``savefig`` then lays the figure out once
    more before drawing it (a full draw pass that only a real engine needs): a quarter of the time of saving a
    figure. Removing the placeholder writes the same pixels (the same PNG bytes). Every study calls this
    before saving a figure, so it also installs :func:`share_mathtext_cache`."""
    share_mathtext_cache()
    fig.tight_layout()
    rc = pyplot().rcParams
    if not (rc["figure.autolayout"] or rc["figure.constrained_layout.use"]):
        fig.set_layout_engine(None)       # None only means "no engine" when neither rc layout is switched on


class Figures:
    """Creates and saves the figures of one study into ``out_dir``; ``captions`` lists them in order."""

    def __init__(self, out_dir):
        self.out = pathlib.Path(out_dir)
        self.plt = style()
        self.captions: dict = {}

    def new(self, *args, **kw):
        return self.plt.subplots(*args, **kw)

    def save(self, fig, name: str, caption: str) -> str:
        tight_layout(fig)
        with atomic_path(self.out / name) as tmp:
            fig.savefig(tmp, format="png", **PNG_OPTIONS)
        self.plt.close(fig)
        self.captions[name] = caption
        return name


def thin_stride(n_samples: int, max_points: int = MAX_POINTS) -> int:
    """The stride ``k`` (``>= 1``) that leaves at most about ``max_points`` of ``n_samples`` samples:
    ``x[::k]`` plus the last sample. For smooth traces only (a stride skips narrow peaks)."""
    return max(1, -(-int(n_samples) // int(max_points)))


def thinned(y, stride: int):
    """``y[::stride]`` along the first axis, with the last sample kept (the line ends where it ended)."""
    y = np.asarray(y)
    if stride <= 1:
        return y
    idx = np.arange(0, y.shape[0], stride)
    if idx[-1] != y.shape[0] - 1:
        idx = np.append(idx, y.shape[0] - 1)
    return y[idx]


def thinned_markers(y, stride: int, markevery: tuple):
    """Sample indices for a thinned line ``y : (T,)`` whose markers sit where ``markevery = (start, step)`` puts them
    on the full line: every ``stride``-th sample, the marker samples, the last one and those of the smallest and
    the largest value (so the axes autoscale as for the full line). Returns ``(indices, positions of the markers
    among them)``, for ``ax.plot(t[indices], y[indices], markevery=positions)``."""
    y = np.asarray(y)
    n = y.shape[0]
    start, step = markevery
    marks = np.arange(start, n, step)
    keep = [n - 1, int(np.nanargmin(y)), int(np.nanargmax(y))] if np.isfinite(y).any() else [n - 1]
    idx = np.union1d(np.union1d(np.arange(0, n, max(1, stride)), marks), keep)
    return idx, np.searchsorted(idx, marks).tolist()


def mark_events(ax, events) -> None:
    """Dotted vertical lines at ``events = [(t, label), ...]``, labelled at the top inside the axes."""
    for tv, lab in events:
        ax.axvline(tv, color="k", ls=":", lw=0.8)
        ax.text(tv, 0.98, f" {lab}", transform=ax.get_xaxis_transform(), va="top", ha="left", fontsize=7)


def integer_axis(ax, which: str = "x") -> None:
    """Integer tick labels (iterations, steps, rounds)."""
    (ax.xaxis if which == "x" else ax.yaxis).set_major_locator(MaxNLocator(integer=True))


def positive(y) -> np.ndarray:
    """``y`` as a float array with non-positive entries replaced by NaN (not drawn on a log axis)."""
    y = np.asarray(y.detach().cpu() if isinstance(y, torch.Tensor) else y, dtype=float).copy()
    y[~(y > 0)] = np.nan
    return y


def convergence(figs: Figures, K_history, K_ref, *, title: str, entry_unit: str, name: str, caption: str,
                mark_diagonal: bool = False) -> str:
    """Two panels: every entry of ``K_k`` against the iteration, and ``||K_k - K*||_F / ||K*||_F``."""
    Kh = np.asarray(K_history)
    K_ref = np.asarray(K_ref)
    err = np.linalg.norm(Kh - K_ref, axis=(-2, -1)) / np.linalg.norm(K_ref)
    fig, (a1, a2) = figs.new(1, 2, figsize=(7.4, 3.0))
    it = np.arange(Kh.shape[0])
    for i in range(Kh.shape[-2]):
        for j in range(Kh.shape[-1]):
            a1.plot(it, Kh[:, i, j], lw=0.7, marker="." if (mark_diagonal and i == j) else None)
    a1.set_xlabel("policy iteration k")
    a1.set_ylabel(f"entries of $K_k$\n{entry_unit}")
    a1.set_title(f"all {Kh.shape[-2] * Kh.shape[-1]} entries of $K_k$")
    a2.semilogy(it, positive(err), marker="o")
    a2.set_xlabel("policy iteration k")
    a2.set_ylabel(r"$\|K_k - K^*\|_F\, /\, \|K^*\|_F$ " + DIMENSIONLESS)
    a2.set_title(r"relative error against the model-based $K^*$")
    for a in (a1, a2):
        integer_axis(a)
    fig.suptitle(title, fontsize=9)
    return figs.save(fig, name, caption)


def detector_panels(figs: Figures, runs: dict, *, T_attack: float, state: str, unit: str, name: str, title: str,
                    caption: str, starts: dict, state_desc: str = "measured minus attack-free measured state") -> str:
    """The residual detector of each design, one column per design.

    ``runs[d] = (t, deviation, traces)``: ``deviation`` is ``||xbar - xbar_attack_free||`` without noise,
    ``traces`` the second output of ``_common.detector_monte_carlo``. ``state`` is the mathtext symbol of
    the measured state (``\\bar x``), ``unit`` its unit, ``state_desc`` says in words what the difference is;
    ``starts[d]`` says why the traces of design ``d`` start where they do (the end of its exploration).
    Rows: deviation with the noise magnitude of the attack-free draw; chi-square statistic attacked and
    attack-free with its threshold; CUSUM attacked and attack-free with its threshold (symlog axis, so
    ``S_k = 0`` is drawn).
    """
    cols = list(runs)
    fig, axes = figs.new(3, len(cols), figsize=(4.8 * len(cols), 8.0), sharex="col", squeeze=False)
    for c, d in enumerate(cols):
        t, dev, tr = runs[d]
        color = DESIGN_COLORS.get(d, "C2")
        lab = DESIGN_LABELS.get(d, d)
        t = np.asarray(t)
        inside = (t > tr["window"][0]) & (t <= tr["window"][1])       # samples with a one-step residual
        ax = axes[0, c]
        ax.semilogy(t, positive(tr["noise_norm"]), color="0.6", lw=0.6, label="attack-free: noise of draw 0")
        ax.semilogy(t, positive(dev), color=color, lw=1.2, label="attacked, noise-free deviation")
        ax.set_ylabel(rf"$\|{state} - {state}_{{free}}\|_2$ {unit}" + "\n" + state_desc, fontsize=8)
        ax.set_title(f"{lab} design\n{starts[d]}")
        for row, key, thr, ylabel in ((1, "chi2", tr["chi2_threshold"], r"$\chi^2$ statistic $g_k$ " + DIMENSIONLESS),
                                      (2, "cusum", tr["cusum_threshold"], r"CUSUM $S_k$ " + DIMENSIONLESS)):
            ax = axes[row, c]
            free = np.asarray(tr[f"{key}_attack_free"], dtype=float)
            att = np.asarray(tr[f"{key}_attacked"], dtype=float)
            if key == "chi2":
                free, att = positive(free), positive(att)
            ax.plot(t[inside], free[inside], color="0.55", lw=1.6, label="attack-free (draw 0)")
            ax.plot(t[inside], att[inside], color=color, lw=0.7, label="attacked (draw 0)")
            ax.axhline(thr, color="k", ls="--", lw=0.8, label=f"threshold {thr:.3g}")
            if np.allclose(free[inside], att[inside], rtol=1e-6, atol=0, equal_nan=True):
                ax.text(0.99, 0.03, "attacked = attack-free, sample by sample", transform=ax.transAxes, ha="right",
                        fontsize=7, bbox=dict(fc="w", ec="0.7", lw=0.5))
            if key == "chi2":
                ax.set_yscale("log")
                if np.nanmax(att[inside]) / np.nanmin(free[inside]) > 100:     # many decades: major labels only
                    ax.yaxis.set_minor_formatter(NullFormatter())
            else:
                ax.set_yscale("symlog", linthresh=1.0)
                ax.set_ylim(bottom=0)
            ax.set_ylabel(ylabel)
        axes[-1, c].set_xlabel("t (s)")
        for ax in axes[:, c]:
            ax.axvline(T_attack, color="k", ls=":", lw=0.8)
            ax.legend(loc="best")
        axes[0, c].text(T_attack, 0.02, " attack starts", transform=axes[0, c].get_xaxis_transform(), fontsize=7)
    fig.suptitle(title, fontsize=9)
    return figs.save(fig, name, caption)
