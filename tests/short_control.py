"""Control episodes of a few steps and one iLQR iteration in the laboratory (the protocol's
40 steps are tested in test_control.py): the wiring is the same, at a tenth of the cost.
`shorten(setattr)` patches this process; run as a script, this file is `python mse2c.py`
with short episodes, the worker of the tiny table1 tests (their models' analyses run in
the workers)."""

import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import control                                          # noqa: E402
from lab import figures                                  # noqa: E402

STEPS = 4


def shorten(setattr, steps=STEPS):
    """Patch `control.control_report` (what `control.analysis` runs) and
    `figures.control_episode` through setattr (pytest's monkeypatch.setattr, or the builtin)."""
    real, episode = control.control_report, control.control_episode

    def short(params, cfg, n_tasks=None, seed=0, settings=None, keep=0, roadmap=None,
              protocol="corner"):
        if settings is None:
            settings = control.ControlSettings() if roadmap is None else control.ROADMAP_SETTINGS
        settings = dataclasses.replace(settings, steps=steps, iterations=1)
        return real(params, cfg, n_tasks, seed, settings, keep, roadmap, protocol)

    setattr(control, "control_report", short)
    setattr(figures, "control_episode", lambda *args: episode(
        *args[:5], dataclasses.replace(args[5], steps=steps, iterations=1), *args[6:]))


if __name__ == "__main__":
    shorten(setattr)
    from lab.cli import main
    main(sys.argv[1:])
