"""The experiments' shared helpers: PASS/FAIL lines and exit status, atomic writes, and tools/compare_results.py."""
import io
import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

from _common import atomic_path, check, finish, write_json  # noqa: E402
from _report import plural, table  # noqa: E402

COMPARE = ROOT / "tools" / "compare_results.py"


def test_finish_pass_and_fail_lines():
    s = io.StringIO()
    assert finish("study", {"a": check(True, "fine")}, stream=s) == 0
    assert s.getvalue().startswith("PASS study:")
    s = io.StringIO()
    checks = {"a": check(True, "fine"), "arrl_exact": check(False, "error 5e-05, required <= 1e-06")}
    assert finish("study", checks, stream=s) == 1
    line = s.getvalue()
    assert line.startswith("FAIL study:") and "arrl_exact" in line and "5e-05" in line and line.count("\n") == 1


def test_atomic_write_leaves_no_partial_file(tmp_path):
    target = tmp_path / "results.json"
    write_json(target, {"x": 1.5})
    try:
        with atomic_path(target) as tmp:
            tmp.write_text("{half")
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        pass
    assert json.loads(target.read_text()) == {"x": 1.5}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_report_helpers():
    assert plural(1, "run") == "1 run" and plural(2, "run") == "2 runs" and plural(2, "entry", "entries") == "2 entries"
    assert table(["a"], [], empty="not run in quick mode") == ["*Not run in quick mode.*"]


def _compare(tmp_path, old, new, *args):
    (tmp_path / "old" / "s").mkdir(parents=True)
    (tmp_path / "new" / "s").mkdir(parents=True)
    (tmp_path / "old" / "s" / "results.json").write_text(json.dumps(old))
    (tmp_path / "new" / "s" / "results.json").write_text(json.dumps(new))
    return subprocess.run([sys.executable, str(COMPARE), str(tmp_path / "old"), str(tmp_path / "new"), *args],
                          capture_output=True, text=True, timeout=60)


def test_compare_results_reports_moved_keys(tmp_path):
    proc = _compare(tmp_path, {"a": 1.0, "b": [1.0, 2.0], "runtime_s": 3.0, "gone": 1},
                    {"a": 1.0 + 1e-12, "b": [1.0, 2.5], "runtime_s": 9.0, "new": 2}, "--rtol", "1e-9")
    assert proc.returncode == 1
    assert "b[1]" in proc.stdout and "gone" in proc.stdout and "runtime_s" not in proc.stdout
    assert "a:" not in proc.stdout.replace("added", "")


def test_compare_results_same_within_tolerance(tmp_path):
    proc = _compare(tmp_path, {"a": 1.0, "flag": True}, {"a": 1.0 + 1e-12, "flag": True, "extra": 1}, "--rtol", "1e-9")
    assert proc.returncode == 0 and "same" in proc.stdout


def test_threads_argument_and_provenance():
    import torch
    from _common import make_parser, provenance, set_threads
    args = make_parser("x", default_out="o").parse_args(["--threads", "1"])
    before = torch.get_num_threads()
    try:
        assert set_threads(args.threads) == 1 and torch.get_num_threads() == 1
        prov = provenance()
    finally:
        torch.set_num_threads(before)
    assert prov["threads"] == 1 and prov["torch"] == torch.__version__
    assert prov["cpu_model"] and prov["arrl_torch"] and "git_commit" in prov
    assert make_parser("x", default_out="o").parse_args([]).threads == 1


def test_threads_bound_numpy_and_scipy_blas():
    # The single-problem learner runs on NumPy's and SciPy's OpenBLAS: --threads bounds their pools too, read back
    # through OpenBLAS's own get-num-threads.
    import importlib
    if not sys.platform.startswith("linux"):
        pytest.skip("the OpenBLAS libraries are found through /proc/self/maps")
    importlib.import_module("scipy.linalg")                        # (SciPy's OpenBLAS is mapped)
    from _common import blas_thread_counts, blas_threads, set_threads
    before = blas_thread_counts()
    if not before:
        pytest.skip("no OpenBLAS library in this process")
    try:
        set_threads(1)
        assert set(blas_thread_counts().values()) == {1}
        blas_threads(2)
        assert set(blas_thread_counts().values()) == {2}
    finally:
        for n in set(before.values()):
            blas_threads(n)


def _run_script(tmp_path, body: str):
    import subprocess
    import sys
    exp = pathlib.Path(__file__).resolve().parents[1] / "experiments"
    script = tmp_path / "study.py"
    script.write_text(f"import sys\nsys.path.insert(0, {str(exp)!r})\nfrom _common import check, prepare_out, run\n"
                      + body)
    return subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)


def test_experiment_folder_complete_only_when_the_study_returns(tmp_path):
    """prepare_out marks the folder INCOMPLETE; run() swaps the marker for COMPLETE with the verdict;
    a study that raises leaves INCOMPLETE with the error, and the next run says what it replaces."""
    import json
    from arrl_torch.sweep import folder_status
    out = tmp_path / "out"
    body = ("def main():\n    d = prepare_out(sys.argv[1] if len(sys.argv) > 1 else {out!r})\n"
            "    (d / 'results.json').write_text('{{}}')\n"
            "    if {fail}:\n        raise RuntimeError('stopped half way')\n"
            "    return {{'acceptance_checks': {{'x': check(True, 'ok')}}}}\nrun(main, 'demo')\n")
    proc = _run_script(tmp_path, body.format(out=str(out), fail=True))
    assert proc.returncode != 0
    st = folder_status(out)
    assert st["state"] == "incomplete" and "stopped half way" in st["marker"]["error"]
    proc = _run_script(tmp_path, body.format(out=str(out), fail=False))
    assert proc.returncode == 0, proc.stderr
    assert "replacing an INCOMPLETE run" in proc.stderr
    st = folder_status(out)
    assert st["state"] == "complete" and st["marker"]["acceptance"] == "PASS"
    assert "results.json" in json.loads((out / "COMPLETE").read_text())["files"]


def test_early_ray_only_for_a_local_ray_backend(monkeypatch):
    from _ray_early import boot_local_ray, wants_local_ray
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert wants_local_ray(["--out", "x", "--backend", "ray", "--workers", "2"])
    assert wants_local_ray(["--backend=ray"])
    assert not wants_local_ray(["--out", "x"])                                   # serial by default
    assert not wants_local_ray(["--backend", "serial"])
    assert not wants_local_ray(["--backend", "ray", "--address", "host:6379"])   # a cluster: nothing to start
    assert not wants_local_ray(["--backend", "ray", "--help"])
    assert not wants_local_ray(["--backend", "ray", "--no-early-ray"])
    assert boot_local_ray(["--backend", "serial"], ["json"]) is None             # returns at once, starts nothing
    monkeypatch.setenv("RAY_ADDRESS", "auto")
    assert not wants_local_ray(["--backend", "ray"])
