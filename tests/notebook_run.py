"""The tutorial's quick run, started in a thread as soon as the suite is collected (conftest):
its kernel, a process of its own, runs on the second core while the other tests run on
the first, and `tests/test_notebook.py` waits for it."""

import os
import threading
from pathlib import Path

import nbformat
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parent.parent
_run = {}


def start():
    """Start the quick run in a thread, once."""
    if "thread" in _run:
        return

    def execute():
        try:
            nb = nbformat.read(ROOT / "tutorial.ipynb", as_version=4)
            _run["source"] = nb
            client = NotebookClient(nb, timeout=600, kernel_name="python3",
                                    resources={"metadata": {"path": str(ROOT)}})
            client.execute(env=dict(os.environ, MSE2C_QUICK="1"))
            _run["nb"] = nb
        except BaseException as error:         # handed to the test, which raises it
            _run["error"] = error

    _run["thread"] = threading.Thread(target=execute, daemon=True)
    _run["thread"].start()


def result():
    """Wait for the quick run: -> the executed notebook; raises what the run raised."""
    start()
    _run["thread"].join()
    if "error" in _run:
        raise _run["error"]
    return _run["nb"]
