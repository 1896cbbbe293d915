"""Hypothesis profiles: the suite draws the same examples on every run.

"reproducible", loaded here: derandomize=True, so each property test draws its examples
from a seed fixed by the test itself, on every run and machine, and no example database is
read or written. "explore": fresh random examples on each run, to look for new failures:
`python -m pytest --hypothesis-profile=explore`. Either way, each test bounds its own cost
with settings(max_examples=..., deadline=None).

One BLAS thread per process, as the multi-model runs use: at the tests' small sizes a second
OpenBLAS thread costs more than it brings (ms-E2C(7), batch 32: 0.05 s a step with one
thread, 0.18 s with two, on 2 cores; docs/speed.md). Set before NumPy is first imported;
a value the caller set is kept. The notebook's kernel and the command-line subprocesses
inherit it.

lab.variants is imported once here, so that every test can build every Config: it plugs the
laboratory's options (BatchNorm, orthogonal weights, A = I + v r^T, the decoder inputs "mean"
and "marginal", Non-linear E2C, the conv encoder) into mse2c's section 5 tables."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

from hypothesis import settings  # noqa: E402  (after the thread count is set)

import lab.variants  # noqa: F401,E402  (every option of section 5, for the model tests)

settings.register_profile("reproducible", derandomize=True, database=None, deadline=None)
settings.register_profile("explore", derandomize=False, deadline=None)
settings.load_profile("reproducible")


def pytest_collection_modifyitems(items):
    """The notebook's quick run starts now, beside the other tests, when it is selected."""
    if any(item.name == "test_tutorial_executes_in_quick_mode_without_error" for item in items):
        import notebook_run
        notebook_run.start()


# With MSE2C_RECORD_TESTS=1, the suite writes its own record, results/tests/run.json: the
# command, the tests run and passed, the wall time, the cores and the machine's speed
# measured as the suite starts (the README quotes the suite's time from it).
_record = {}


def pytest_sessionstart():
    if os.environ.get("MSE2C_RECORD_TESTS") == "1":
        import time
        from lab.runs import _machine
        _record.update(started=time.perf_counter(), machine=_machine())


def pytest_runtest_logreport(report):
    if _record and (report.when == "call" or report.outcome != "passed"):
        _record[report.outcome] = _record.get(report.outcome, 0) + 1


def pytest_sessionfinish(exitstatus):
    if _record:
        import time
        from pathlib import Path
        from lab.runs import _write_json
        _write_json(Path(__file__).resolve().parent.parent / "results" / "tests" / "run.json", {
            "command": "python -m pytest", **{k: _record.get(k, 0) for k in ("passed", "failed",
                                                                         "skipped")},
            **_record["machine"], "wall_seconds": round(time.perf_counter() - _record["started"], 1)})
