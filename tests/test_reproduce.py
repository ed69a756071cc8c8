"""tools/reproduce.py: the one-process runner reports a failing study and goes on; studies do not see each
other's process state (default dtype, random state, matplotlib rc settings, warnings)."""
import importlib.util
import json
import pathlib
import textwrap

import pytest
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]


def load_runner():
    spec = importlib.util.spec_from_file_location("_reproduce_runner", ROOT / "tools" / "reproduce.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# Records what a fresh study sees, then changes all of it (as a careless study might).
PROBE = """
import argparse, json, pathlib, sys, warnings
import matplotlib
import torch
p = argparse.ArgumentParser()
p.add_argument("--out", type=pathlib.Path); p.add_argument("--threads", type=int); p.add_argument("--quick", action="store_true")
a = p.parse_args()
a.out.mkdir(parents=True, exist_ok=True)
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("default")
    warnings.warn("shown in every study", UserWarning)
seen = dict(dtype=str(torch.get_default_dtype()), draw=float(torch.rand(())), font=matplotlib.rcParams["font.size"],
            argv=sys.argv[1:], name=__name__, warned=len(w))
(a.out / "seen.json").write_text(json.dumps(seen))
torch.set_default_dtype(torch.float64)
torch.manual_seed(123)
matplotlib.rcParams["font.size"] = 31
warnings.simplefilter("ignore")
print("PASS probe")
"""


@pytest.fixture
def fake_studies(tmp_path):
    exp = tmp_path / "experiments"
    exp.mkdir()
    (exp / "probe.py").write_text(textwrap.dedent(PROBE))
    (exp / "fails.py").write_text("import sys\nprint('FAIL fails: a check failed')\nsys.exit(1)\n")
    (exp / "raises.py").write_text("from arrl_torch.errors import ParameterError\nraise ParameterError('x: bad')\n")
    (exp / "returns.py").write_text("x = 1\n")
    studies = (("first", "probe.py", ()), ("fails", "fails.py", ()), ("raises", "raises.py", ()),
               ("returns", "returns.py", ()), ("second", "probe.py", ()))
    return exp, studies


def test_failures_reported_and_the_run_goes_on(fake_studies, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    runner = load_runner()
    exp, studies = fake_studies
    status = runner.main(["--out", str(tmp_path / "res"), "--quick"], studies=studies, experiments=exp)
    out = capsys.readouterr()
    assert status == 1
    lines = out.out.splitlines()
    summary = lines[lines.index("== summary") + 1:]
    assert summary == ["PASS  first", "FAIL  fails (exit status 1; its output above says why)",
                       "FAIL  raises (exit status 1; its output above says why)", "PASS  returns", "PASS  second",
                       "2 of 5 studies failed"]
    assert "ParameterError: x: bad" in out.err                       # the traceback of the study that raised
    first = json.loads((tmp_path / "res" / "first" / "seen.json").read_text())
    second = json.loads((tmp_path / "res" / "second" / "seen.json").read_text())
    # the second study starts from the state the first one found, not the one it left
    assert {k: v for k, v in first.items() if k != "argv"} == {k: v for k, v in second.items() if k != "argv"}
    assert first["dtype"] == "torch.float32" and first["font"] != 31 and first["warned"] == 1
    assert first["name"] == "__main__"
    assert torch.get_default_dtype() == torch.float32                 # nothing leaks into the caller
    assert first["argv"] == ["--out", str(tmp_path / "res" / "first"), "--threads", "1", "--quick"]


def test_all_passing_exits_zero_and_only_selects(fake_studies, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    runner = load_runner()
    exp, studies = fake_studies
    assert runner.main(["--out", str(tmp_path / "res"), "--only", "first", "returns"], studies=studies,
                       experiments=exp) == 0
    assert capsys.readouterr().out.splitlines()[-3:] == ["PASS  first", "PASS  returns", "all 2 studies passed"]
    with pytest.raises(SystemExit):
        runner.main(["--out", str(tmp_path / "res"), "--only", "nope"], studies=studies, experiments=exp)


def test_processes_mode(fake_studies, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    runner = load_runner()
    exp, studies = fake_studies
    status = runner.main(["--out", str(tmp_path / "res"), "--processes", "--only", "first", "fails"],
                         studies=studies, experiments=exp)
    assert status == 1
    assert capsys.readouterr().out.splitlines()[-3:] == [
        "PASS  first", "FAIL  fails (exit status 1; its output above says why)", "1 of 2 studies failed"]


def test_the_study_list_matches_the_scripts():
    runner = load_runner()
    names = [s[0] for s in runner.STUDIES]
    assert len(names) == len(set(names)) == 9
    for _, script, _ in runner.STUDIES:
        assert (ROOT / "experiments" / script).is_file()


def test_shared_mathtext_cache_writes_the_same_png_bytes(tmp_path, monkeypatch):
    """experiments/_plots.share_mathtext_cache (one mathtext parse cache for the figures of every study in the
    process) changes no pixel: a log-axis figure with mathtext labels, saved before and after installing it."""
    import io
    import sys
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import numpy as np
    from matplotlib import mathtext
    import _plots
    # matplotlib's own cache, also when an earlier test of this process installed the shared one
    own = getattr(mathtext.MathTextParser, "_arrl_unshared_parse_cached", mathtext.MathTextParser._parse_cached)
    monkeypatch.setattr(mathtext.MathTextParser, "_parse_cached", own)
    monkeypatch.setattr(mathtext.MathTextParser, "_arrl_shared_cache", False, raising=False)

    def png():
        plt = _plots.style()
        fig, ax = plt.subplots()
        t = np.linspace(0.0, 10.0, 200)
        ax.semilogy(t, 1e-6 + np.abs(np.sin(t)), label=r"$\|x_k\|$")
        ax.set_ylabel(r"$\|K_k - K^*\|_F$")
        ax.legend()
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", **_plots.PNG_OPTIONS)
        plt.close(fig)
        return buf.getvalue()

    before = png()
    assert _plots.share_mathtext_cache()
    assert png() == before and png() == before        # a cold and a warm shared cache
    assert "_plots" in sys.modules
