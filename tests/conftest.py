"""Hypothesis profiles: the suite draws the same examples on every run.

"reproducible", loaded here: derandomize=True, so each property test draws its examples
from a seed fixed by the test itself, on every run and machine, and no example database is
read or written. "explore": fresh random examples on each run, to look for new failures:
`python -m pytest --hypothesis-profile=explore`. Either way, each test bounds its own cost
with settings(max_examples=..., deadline=None)."""

from hypothesis import settings

settings.register_profile("reproducible", derandomize=True, database=None, deadline=None)
settings.register_profile("explore", derandomize=False, deadline=None)
settings.load_profile("reproducible")
