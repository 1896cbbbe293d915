"""Every time the documents quote, held to the record that the command it times writes.

A time phrase of docs/*.md or results/README.md (a number, a range or a word such as "a
minute", before ms, s, min, h, seconds, minutes, hours or days, outside code; a bare
"minutes" or "days" with neither is not read) must lie inside one of the phrases registered
here:

- QUOTED: made again from the committed records (a `run.json`'s `wall_seconds`, `cores` and
  `speed`, a model's `metrics.json`'s `seconds` and `speed_ms`, ...) at the precision it is
  printed, and compared with the page's text; a budget at the reference speed of 65 ms per
  `loss_and_grads` is made as the record's time x 65 / the record's speed, and "about N"
  is held within the rounding the word implies (about a day: half a day to a day and a
  half);
- PENDING: quoted from a record that a command is still to write; held to it once it is there;
- PRINTED: printed by a command that writes no record, which the page says beside it;
- NOT_MEASURED: no measurement at all, with the reason.

A time added to a page without its record fails here, as does a record whose numbers the
page no longer gives, and a registered phrase that the page no longer prints. A table column
whose heading names a unit of time is held row by row (TIMED_COLUMNS). Reads text and JSON
only."""

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = ["README.md", "results/README.md", "tutorial.ipynb",
         *sorted(f"docs/{p.name}" for p in (ROOT / "docs").glob("*.md"))]
REFERENCE_MS = 65      # the reference speed budgets are scaled to: a slow 2-core machine


# ---------------------------------------------------------------------------------------
# the pages, and the time phrases in them

CODE_BLOCK = re.compile(r"^[ \t]*```.*?^[ \t]*```", re.S | re.M)


def mask(text):
    """Each inline code span overwritten, position for position, so that a path or an
    option in code is never read as a time."""
    return re.sub(r"`[^`]*`", lambda m: "\x01" * len(m.group()), text)


def source(name):
    """A page's Markdown: a .md file's text; of the notebook, its Markdown cells'."""
    if name.endswith(".ipynb"):
        cells = json.loads((ROOT / name).read_text())["cells"]
        return "\n\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "markdown")
    return (ROOT / name).read_text()


def page(name):
    """A page as one line (whitespace runs made one space, code blocks dropped) -> (text,
    mask(text))."""
    text = " ".join(CODE_BLOCK.sub(" ", source(name)).split())
    return text, mask(text)


NUMBER = r"\d+(?:[.,]\d+)*"
# a number, or a range or list of them: 21 to 140, 20.8-22.9, 54, 111 and 140
SPAN = rf"{NUMBER}(?:\s?(?:-|–|to|and|or|,|, and|, or)\s?{NUMBER})*"
SHORT = r"(?:ms|s|sec|min|h|hr)"
LONG = r"(?:milliseconds?|seconds?|minutes?|hours?|days?|weeks?)"
WORDS = (r"(?:an?|one|two|three|four|five|six|seven|eight|nine|ten|twenty|thirty|forty|fifty"
         r"|sixty|ninety|a few|half an?|several)")
TIME = re.compile(
    rf"(?<![\w.])(?:{SPAN}[ -]?(?:{SHORT}|{LONG})(?:\s{NUMBER}\s?(?:s|min|seconds?|minutes?))*"
    rf"|\b{WORDS}\s{LONG})(?![\w/-])", re.IGNORECASE)
# "a second" is a time before punctuation or one of these, and an ordinal before a noun
# ("a second run", "a second BLAS thread")
AFTER_A_SECOND = {"on", "at", "per", "of", "or", "and", "to", "in", "for", "each", "a"}


def time_phrases(masked):
    """-> [(start, end)] of every time phrase of a masked page."""
    found = []
    for m in TIME.finditer(masked):
        after = re.match(r"\s([A-Za-z]+)", masked[m.end():])
        if (re.fullmatch(r"(?:an?|one) second", m.group(), re.I) and after
                and after.group(1) not in AFTER_A_SECOND):
            continue
        found.append((m.start(), m.end()))
    return found


def test_the_scan_finds_every_form_of_time_and_nothing_else():
    times = ["4 min 19 s", "1.6 h", "about 30 minutes", "(59.3 min)", "21 to 140 min",
             "54, 111 and 140 min", "20.8-22.9 ms", "within a minute", "(a second)",
             "a few seconds", "about a day", "3559 s (59.3 min)", "a 10-minute run"]
    for text in times:
        assert time_phrases(mask(text)), text
    for text in ["5 steps", "`runs/5s/`", "`--steps 5000 -s 3`", "a second run", "a second BLAS",
                 "ms-E2C(5) 10.55, ms-E2C(7)", "1.6 times as many", "9000 steps of 128",
                 "k²/s² = 4", "1.5x within minutes", "seed 0, ms-E2C(5)"]:
        assert time_phrases(mask(text)) == [], text
    text = "takes 4 min 19 s, then"
    assert [text[a:b] for a, b in time_phrases(mask(text))] == ["4 min 19 s"]


# ---------------------------------------------------------------------------------------
# the records

def record(path):
    return json.loads((ROOT / path).read_text())


def run(folder):
    """A command's run.json: -> (wall seconds, cores, ms per loss_and_grads)."""
    r = record(f"{folder}/run.json")
    return r["wall_seconds"], r["cores"], r["speed"]["loss_and_grads_ms"]


def models(pattern):
    """{folder name relative to results/: metrics.json} for the model folders matching."""
    return {str(p.parent.relative_to(ROOT / "results")): json.loads(p.read_text())
            for p in sorted((ROOT / "results").glob(f"{pattern}/metrics.json"))}


def min_s(seconds):
    """258.7 -> "4 min 19 s", to the second."""
    whole = round(seconds)
    return f"{whole // 60} min {whole % 60} s"


def at_reference(seconds, speed):
    """A time at `speed` ms per loss_and_grads as at the reference speed: "6.6 min"."""
    return f"{seconds * REFERENCE_MS / speed / 60:.1f} min"


def span(values, digits=0):
    """[23.8, ..., 44.0] -> "24 to 44": the least and the largest."""
    return f"{min(values):.{digits}f} to {max(values):.{digits}f}"


def below(value, bound, printed):
    """ "within a minute", "under a minute": the value below the bound. -> printed, or the
    value."""
    return printed if value < bound else f"{value:.3g} (not {printed})"


def script_runs(script):
    """The run folders a results/tuning script trains, one line of its here-documents each."""
    text = (ROOT / "results" / "tuning" / script).read_text()
    return [line.split()[0] for block in re.findall(r"<<'RUNS'\n(.*?)\nRUNS", text, re.S)
            for line in block.splitlines()]


def tuning_seconds(script):
    folders = script_runs(script)
    return len(folders), sum(record(f"results/tuning/{name}/metrics.json")["seconds"]
                             for name in folders)




def map_over_training_calls(batch, steps):
    """The seconds of each map_over_training.py output of `steps` steps of `batch`: its last
    line, "done in N s", after one line per 500 steps ("seed batch step ...")."""
    found = []
    for path in sorted((ROOT / "results/tuning/main-job/map-over-training").glob("*.txt")):
        *lines, done = path.read_text().splitlines()
        last = lines[-1].split()
        if (int(last[1]), int(last[2])) == (batch, steps):
            found.append(float(re.fullmatch(r"done in (\d+) s", done).group(1)))
    return found


def lab_models():
    """results/lab's twenty lab-sized models: (seconds, speed_ms) of each, from its own
    metrics.json, which run.json's per-model seconds agree with."""
    listed = record("results/lab/run.json")["models"]
    found = []
    for name, entry in listed.items():
        m = record(f"results/lab/{name}/metrics.json")
        assert m["seconds"] == entry["seconds"], name
        found.append((m["seconds"], m["speed_ms"]))
    return found


# ---------------------------------------------------------------------------------------
# the quoted times, each made again from its records

@dataclass(frozen=True)
class Quoted:
    page: str
    phrase: str                    # as the page prints it, on one line
    made: Callable[[], str]        # the phrase as the records give it


def _main_wall():
    wall, cores, speed = run("results/main")
    return f"({wall:.1f} s; {min_s(wall)})"


def _main_speed():
    return (f"({run('results/main')[2]:.1f} ms per `loss_and_grads` of ms-E2C(5) at N = 128, "
            "measured at the start)")


def _spread_models_sum():
    total = sum(m["seconds"] for m in models("spread/*/*-seed*").values())   # not two-threads/
    return (f"`spread.md` sums every model's own `seconds` (its `metrics.json`): {total / 60:.0f}"
            " min, beside other jobs")


def _kernel_models(part, n):
    """results/kernels/<part>'s n models: their own seconds summed, their speeds' span."""
    def made():
        found = models(f"kernels/{part}/*/*-seed*").values()
        return (f"the {n} models' own `seconds` sum to {sum(m['seconds'] for m in found) / 60:.0f}"
                f" min, two at a time on 2 cores at {span([m['speed_ms'] for m in found])} ms "
                "per `loss_and_grads`") if len(found) == n else f"{len(found)} models, not {n}"
    return made


def _heldout_models_sum():
    total = sum(m["seconds"] for m in models("heldout/Haswell/*-seed*").values())
    return f"models' own `seconds` sum to {total / 60:.0f} min, two at a time beside other jobs"


def _spread_from_nothing():
    """spread trains the main job's two models, two at once, for each seed and kernel: from
    nothing, as many times the main job's wall time."""
    r = record("results/spread/run.json")
    n = len(r["seeds"]) * len(r["kernels"])
    wall, cores, speed = run("results/main")
    return (f"it takes about {n} times the main job, which trains the same two models at once: "
            f"{n * wall / 60:.0f} min on {cores} cores at {speed:.1f} ms ({n} x the main job's "
            f"{wall:.1f} s, `results/main/run.json`)")


def _table1_wall():
    wall, cores, speed = run("results/table1")
    return (f"in {wall:.0f} s on {cores} cores at {speed:.1f} ms per `loss_and_grads`, "
            "measured at its start")


def _table1_models():
    """The models' own seconds: Table 1's length (9000 steps) from the least (Global E2C) to
    the largest but ms-E2C(5) with the deconv decoder, that one, and the long part's (45000
    steps) on seed 0, the public recipe's three among them, and on seeds 1 and 2."""
    every = models("table1/*-seed[0-9]")
    short = {k: m["seconds"] / 60 for k, m in every.items() if m["steps"] == 9000}
    deconv = short.pop("table1/ms-e2c-5-deconv-seed0")
    low, high = min(short, key=short.get), max(short, key=short.get)
    long_ = {k: m["seconds"] / 60 for k, m in every.items()
             if m["steps"] == 45000 and k.endswith("seed0")}
    later = [m["seconds"] / 60 for k, m in every.items()
             if m["steps"] == 45000 and not k.endswith("seed0")]
    recipe = [long_[f"table1/{k}-public-recipe-long-seed0"]
              for k in ("e2c", "ms-e2c-5", "ms-e2c-7")]
    names = {"global-e2c": "Global E2C", "ms-e2c-7-mean-consistency-40":
             "ms-E2C(7) with the means decoded and the consistency weight's total at 40"}
    low_name, high_name = (names.get(re.sub(r"^table1/|-seed\d$", "", k), k) for k in (low, high))
    return (f"run from {short[low]:.0f} min ({low_name}) to {short[high]:.0f} min ({high_name}), "
            f"{deconv:.0f} min for ms-E2C(5) with the deconv decoder, and "
            f"{span(long_.values())} min for the long part's models on seed 0 (the public "
            f"recipe's {recipe[0]:.0f}, {recipe[1]:.0f} and {recipe[2]:.0f} min for E2C, "
            f"ms-E2C(5) and ms-E2C(7)); its means-decoded rows' seeds 1 and 2, {span(later)} min")


def _map_over_training():
    return f"{span(map_over_training_calls(128, 7500))} s a call of 7500 steps of 128"


def _deconv():
    m = {k: record(f"results/table1/{k}-seed0/metrics.json")["seconds"] for k in
         ("e2c", "e2c-deconv", "ms-e2c-5", "ms-e2c-5-deconv")}
    slower = [m["e2c-deconv"] / m["e2c"], m["ms-e2c-5-deconv"] / m["ms-e2c-5"]]
    return (f"trains {span(slower, 1)} times slower than the mlp decoder "
            f"({m['e2c-deconv'] / 60:.0f} and {m['ms-e2c-5-deconv'] / 60:.0f} min for E2C and "
            "ms-E2C(5), seed 0, beside other models)")


def _tuning(script, phrase):
    """A row of results/README.md's tuning table: the script's runs, how they run (as the
    phrase says), the sum of their seconds."""
    how = phrase.split(" | ")[1]

    def made():
        n, seconds = tuning_seconds(script)
        return f"{n} runs | {how} | {seconds:.0f} s ({seconds / 60:.1f} min)"
    return Quoted("results/README.md", phrase, made)


def _tuning_sum(script):
    n, seconds = tuning_seconds(script)
    return f"its {n} runs' `seconds` summing to {seconds / 60:.1f} min"


def _main_models():
    e2c, ms = (record(f"results/main/{k}-seed0/metrics.json")["seconds"]
               for k in ("e2c", "ms-e2c-5"))
    return f"({e2c:.0f} s against {ms:.0f} in the committed run"


def _author_length():
    """The public code's 5000 epochs of 18000 windows against Table 1's steps x batch, and
    that many times Table 1's ms-E2C(5) runs: "about a day" holds for half a day to a day and
    a half, for each seed's run."""
    runs = [record(f"results/table1/ms-e2c-5-seed{s}/metrics.json") for s in range(3)]
    settings = runs[0]["training"]
    times = 5000 * 18000 / (settings["steps"] * settings["settings"]["batch"])
    minutes = [m["seconds"] / 60 for m in runs]
    days = [times * t / 60 / 24 for t in minutes]
    a = below(max(days), 1.5, "a") if min(days) >= 0.5 else f"{min(days):.3g}"
    return (f"{times:.0f} times Table 1's {settings['steps']} steps of "
            f"{settings['settings']['batch']}, about {a} day per model at the pace of Table 1's "
            f"ms-E2C(5) runs ({times:.0f} times their {span(minutes)} min, beside other models)")


def _lab_within_a_minute(phrase):
    return lambda: phrase.replace("a minute", below(max(s for s, _ in lab_models()), 60,
                                                    "a minute"))


def _lab_train():
    found = lab_models()
    r = record("results/lab/run.json")
    at = "one model at a time" if r["jobs"] == 1 else f"{r['jobs']} at a time"
    return (f"({span([s for s, _ in found])} s a model on {r['cores']} cores, {at}, at "
            f"{span([v for _, v in found])} ms per `loss_and_grads` as each measured at its "
            f"start; {span([s * REFERENCE_MS / v for s, v in found])} s at {REFERENCE_MS} ms, "
            f"seconds x {REFERENCE_MS} / that speed: the twenty models of `results/lab/run.json`)")


def _of_run(folder, phrase):
    """A phrase of a command's run record, `folder`/run.json: {time} (min and s), {wall}
    (s), {cores}, {speed} (ms) and {reference} (that time at the reference speed)."""
    def made():
        wall, cores, speed = run(folder)
        return phrase.format(time=min_s(wall), wall=wall, cores=cores, speed=speed,
                             reference=at_reference(wall, speed))
    return made


def _main_more(phrase):
    return _of_run("results/main", phrase)


QUOTED = [
    Quoted("results/README.md", "(385.9 s; 6 min 26 s)", _main_wall),
    Quoted("results/README.md", "(62.9 ms per `loss_and_grads` of ms-E2C(5) at N = 128, "
           "measured at the start)", _main_speed),
    Quoted("results/README.md", "`spread.md` sums every model's own `seconds` (its "
           "`metrics.json`): 248 min, beside other jobs", _spread_models_sum),
    Quoted("results/README.md", "models' own `seconds` sum to 259 min, two at a time beside "
           "other jobs", _heldout_models_sum),
    *(Quoted(page, "the 12 models' own `seconds` sum to 32 min, two at a time on 2 cores at 32 "
             "to 38 ms per `loss_and_grads`", _kernel_models("order", 12))
      for page in ("results/README.md", "docs/results.md")),
    Quoted("docs/results.md", "the 14 models' own `seconds` sum to 62 min, two at a time on 2 "
           "cores at 32 to 36 ms per `loss_and_grads`", _kernel_models("consistency", 14)),
    Quoted("results/README.md", "it takes about 20 times the main job, which trains the same "
           "two models at once: 129 min on 2 cores at 62.9 ms (20 x the main job's 385.9 s, "
           "`results/main/run.json`)", _spread_from_nothing),
    Quoted("results/README.md", "in 6 s on 2 cores at 15.9 ms per `loss_and_grads`, "
           "measured at its start", _table1_wall),
    Quoted("results/README.md", "run from 7 min (Global E2C) to 45 min (ms-E2C(7) with the "
           "means decoded and the consistency weight's total at 40), 71 min for ms-E2C(5) with "
           "the deconv decoder, and 21 to 140 min for the long part's models on seed 0 (the "
           "public recipe's 54, 111 and 140 min for E2C, ms-E2C(5) and ms-E2C(7)); its "
           "means-decoded rows' seeds 1 and 2, 10 to 80 min", _table1_models),
    _tuning("run.sh", "11 runs | two at a time, one BLAS thread each | 3559 s (59.3 min)"),
    _tuning("k1.sh", "7 runs | two at a time, one BLAS thread each | 1128 s (18.8 min)"),
    _tuning("global.sh", "7 runs | one at a time, one BLAS thread | 2392 s (39.9 min)"),
    _tuning("adam.sh", "2 runs | two at a time, one BLAS thread each | 367 s (6.1 min)"),
    Quoted("results/README.md", "207 to 939 s a call of 7500 steps of 128", _map_over_training),
    Quoted("docs/results.md", "trains 1.5 to 3.6 times slower than the mlp decoder (25 and 71 "
           "min for E2C and ms-E2C(5), seed 0, beside other models)", _deconv),
    Quoted("docs/training.md", "its 11 runs' `seconds` summing to 59.3 min",
           lambda: _tuning_sum("run.sh")),
    Quoted("docs/training.md", "its 7 runs' `seconds` summing to 18.8 min",
           lambda: _tuning_sum("k1.sh")),
    Quoted("docs/training.md", "the committed run takes 385.9 s on 2 cores at 62.9 ms per "
           "`loss_and_grads` of ms-E2C(5) (`results/main/run.json`), 6.6 min at 65 ms "
           "(385.9 s x 65 / 62.9)", _main_more(
               "the committed run takes {wall:.1f} s on {cores} cores at {speed:.1f} ms per "
               "`loss_and_grads` of ms-E2C(5) (`results/main/run.json`), {reference} at 65 ms "
               "({wall:.1f} s x 65 / {speed:.1f})")),
    Quoted("docs/training.md", "(374 s against 313 in the committed run", _main_models),
    Quoted("docs/training.md", "78 times Table 1's 9000 steps of 128, about a day per model at "
           "the pace of Table 1's ms-E2C(5) runs (78 times their 16 to 20 min, beside other "
           "models)", _author_length),
    Quoted("docs/teaching.md", "a model that trains to a right map within a minute",
           _lab_within_a_minute("a model that trains to a right map within a minute")),
    Quoted("docs/teaching.md", "a model that draws its map within a minute",
           _lab_within_a_minute("a model that draws its map within a minute")),
    Quoted("docs/teaching.md", "(24 to 44 s a model on 2 cores, one model at a time, at 64 to "
           "135 ms per `loss_and_grads` as each measured at its start; 15 to 32 s at 65 ms, "
           "seconds x 65 / that speed: the twenty models of `results/lab/run.json`)", _lab_train),
]


def _notebook():
    wall, cores, speed = run("results/notebook")
    return f"{min_s(wall)} on {cores} cores at {speed:.0f} ms per `loss_and_grads`"


def notebook_run():
    """results/notebook/run.json, which the notebook's last cell writes in lesson mode."""
    return record("results/notebook/run.json")


def _notebook_part(part, phrase):
    """A training part's seconds in the notebook's record, at its speed."""
    def made():
        r = notebook_run()
        return phrase.format(seconds=r["parts_seconds"][part],
                             speed=r["speed"]["loss_and_grads_ms"])
    return made


NOTEBOOK_QUOTED = [
    Quoted("tutorial.ipynb", "Its last run took 4 min 15 s on 2 cores at 63.2 ms per "
           "`loss_and_grads` of ms-E2C(5) at N = 128 (its record, `results/notebook/run.json`; "
           "4.4 min at 65 ms, that time x 65 / 63.2;", _of_run("results/notebook",
               "Its last run took {time} on {cores} cores at {speed:.1f} ms per `loss_and_grads` "
               "of ms-E2C(5) at N = 128 (its record, `results/notebook/run.json`; {reference} at "
               "65 ms, that time x 65 / {speed:.1f};")),
    Quoted("tutorial.ipynb", "(6 min 26 s more at 62.9 ms, `results/main/run.json`)",
           _main_more("({time} more at {speed:.1f} ms, `results/main/run.json`)")),
    Quoted("tutorial.ipynb", "6 min 26 s** on 2 cores at 62.9 ms per `loss_and_grads` "
           "(`results/main/run.json`)", _main_more(
               "{time}** on {cores} cores at {speed:.1f} ms per `loss_and_grads` "
               "(`results/main/run.json`)")),
    Quoted("tutorial.ipynb", "**30 s here** (at 63.2 ms per `loss_and_grads`)", _notebook_part(
        "part 6, the lab-sized model", "**{seconds:.0f} s here** (at {speed:.1f} ms per "
        "`loss_and_grads`)")),
    Quoted("tutorial.ipynb", "**170 s in the last run** on 2 cores at 63.2 ms per "
           "`loss_and_grads`", _notebook_part(
               "part 8", "**{seconds:.0f} s in the last run** on 2 cores at {speed:.1f} ms per "
               "`loss_and_grads`")),
]
QUOTED += NOTEBOOK_QUOTED


# The suite's own time: a run with MSE2C_RECORD_TESTS=1 rewrites results/tests/run.json as it
# ends, so that run cannot hold the README to it; every other run does (SUITE_QUOTED's test).
SUITE_QUOTED = [Quoted("README.md", "the whole suite 1 min 25 s on 2 cores at 25.4 ms "
                       "(`results/tests/run.json`", _of_run("results/tests",
                           "the whole suite {time} on {cores} cores at {speed:.1f} ms "
                           "(`results/tests/run.json`"))]
QUOTED += [
    Quoted("README.md", "took 6 min 26 s on 2 cores at 62.9 ms per `loss_and_grads` of "
           "ms-E2C(5) at N = 128 (`results/main/run.json`; 6.6 min at the reference 65 ms, "
           "that time x 65 / 62.9;", _main_more(
               "took {time} on {cores} cores at {speed:.1f} ms per `loss_and_grads` of ms-E2C(5) "
               "at N = 128 (`results/main/run.json`; {reference} at the reference 65 ms, that "
               "time x 65 / {speed:.1f};")),
    Quoted("README.md", "its last run, 4 min 15 s after the main job on 2 cores at 63.2 ms per "
           "`loss_and_grads` (`results/notebook/run.json`; 4.4 min at 65 ms, that time x 65 / "
           "63.2)", _of_run("results/notebook",
               "its last run, {time} after the main job on {cores} cores at {speed:.1f} ms per "
               "`loss_and_grads` (`results/notebook/run.json`; {reference} at 65 ms, that time x "
               "65 / {speed:.1f})")),
    Quoted("README.md", "A lab-sized model that trains to a right map within a minute",
           _lab_within_a_minute("A lab-sized model that trains to a right map within a minute")),
]


# The notebook's lesson-mode time, the notebook's own record's: results/notebook/run.json,
# written by the notebook's run. Where that file is absent the phrase is listed here; where it
# is present, the phrase is held to it.
PENDING = [
    (Quoted("docs/tests.md", "4 min 15 s on 2 cores at 63 ms per `loss_and_grads`", _notebook),
     "results/notebook/run.json"),
]

# Times a command prints and writes no record of; the page says so beside them.
BENCH = ("`python mse2c.py bench --repeats 60` and "
         "`python benchmarks/torch_baseline.py --repeats 60`")
PRINTED = {
    ("docs/speed.md", "| mlp | 20.8-22.9 ms (about 110-125 GFLOP/s) | 18.3-20.2 ms | 1.11 "
     "(1.08-1.19) | 23.5-25.4 ms | 22.7-25.1 ms | 1.06 (1.01-1.06) |"): BENCH,
    ("docs/speed.md", "| deconv | 64.4-66.3 ms (about 46-47 GFLOP/s) | 61.5-67.6 ms | 1.03 "
     "(0.98-1.05) | 65.0-68.2 ms | 64.9-68.4 ms | 1.00 (0.97-1.02) |"): BENCH,
    ("docs/speed.md", "Of the mlp model's gap of about 2 ms, the five largest matrix products "
     "account for 0.7-0.9 ms: 8.7-8.8 ms in NumPy (OpenBLAS) against 7.9-8.0 ms in PyTorch"):
        f"{BENCH}, and `python benchmarks/torch_baseline.py --products`",
    ("docs/speed.md", "the same model takes 107-156 ms"):
        "`python mse2c.py bench --decode-chunk 768`",
    ("docs/speed.md", "| 137.3 s | 74.1 s |"): "`ROUNDS=2 ./results/tuning/parallel.sh`",
    ("docs/speed.md", "| 122.9 s | 77.2 s |"): "`ROUNDS=2 ./results/tuning/parallel.sh`",
}
PRINTED_SAYS_SO = {"docs/speed.md": [
    "Both commands print their times and write no record",
    "It prints the wall seconds of each round and keeps no record"]}

NOT_MEASURED = {
    ("tutorial.ipynb", "a line every 30 seconds"):
        "how often part 8's runs print their progress: a setting, not a measurement",
    ("docs/training.md", "a line every 5 seconds"):
        "how often `train` prints its progress: a setting of the loop, not a measurement",
    ("docs/teaching.md", "that time scaled to 65 ms per `loss_and_grads`"):
        "the reference speed the lab's times are scaled to (a definition); the scaled times "
        "are results/lab/spread.md's, made by the command from each model's record",
    ("docs/teaching.md", "(20 minutes)"):
        "the lab plan's time for a student to write kl_gaussian_diag: an allotment, not a run",
    ("docs/teaching.md", "(2 minutes)"):
        "the lab plan's time for a student to check it: an allotment, not a run",
}


# ---------------------------------------------------------------------------------------
# the tables whose columns are times

def tables(name):
    """-> [(heading cells, [row cells])] of a page's Markdown tables, code spans masked."""
    lines = CODE_BLOCK.sub("", source(name)).splitlines()
    found = []
    for i, line in enumerate(lines[:-1]):
        if line.startswith("|") and re.match(r"^\|(\s*:?-+:?\s*\|)+\s*$", lines[i + 1]):
            rows, j = [], i + 2
            while j < len(lines) and lines[j].startswith("|"):
                rows.append([c.strip() for c in lines[j].strip().strip("|").split("|")])
                j += 1
            found.append(([mask(c).strip() for c in line.strip().strip("|").split("|")], rows))
    return found


# a unit as a word of its own: not "record's", not "ms-E2C(7)"
UNIT_HEADING = re.compile(rf"(?<![\w'’-])(?:{SHORT}|{LONG})(?![\w-])", re.IGNORECASE)


def _slug(name):
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def _causes_minutes(row):
    """docs/results.md's table of Table 1's untested causes: the minutes of each row's
    seed-0 record (its `seconds`, each model beside other models on 2 cores)."""
    return f"{record(f'results/table1/{_slug(row[0])}-seed0/metrics.json')['seconds'] / 60:.0f}"


TIMED_COLUMNS = {("docs/results.md", "minutes"): _causes_minutes}


def test_every_table_column_of_times_is_its_records():
    held = set()
    for name in PAGES:
        for heading, rows in tables(name):
            for col, cell in enumerate(heading):
                if UNIT_HEADING.search(cell):
                    made = TIMED_COLUMNS.get((name, cell))
                    assert made, f"{name}: the column {cell!r} gives times that no record holds"
                    held.add((name, cell))
                    for row in rows:
                        assert row[col] == made(row), (name, row[0])
    assert held == set(TIMED_COLUMNS)


# ---------------------------------------------------------------------------------------
# the tests

def registered(name):
    """Every phrase registered for a page, of every kind."""
    return ([q.phrase for q in QUOTED + SUITE_QUOTED if q.page == name] +
            [q.phrase for q, _ in PENDING if q.page == name] +
            [p for n, p in PRINTED if n == name] + [p for n, p in NOT_MEASURED if n == name])


def test_every_time_the_pages_give_is_registered():
    unheld = []
    for name in PAGES:
        text, masked = page(name)
        spans = [(m.start(), m.end()) for phrase in registered(name)
                 for m in re.finditer(re.escape(phrase), text)]
        for start, end in time_phrases(masked):
            if not any(a <= start and end <= b for a, b in spans):
                unheld.append(f"{name}: {text[max(0, start - 60):end + 30]!r}")
    assert unheld == [], "times with no record behind them:\n" + "\n".join(unheld)


def test_every_registered_phrase_is_on_its_page():
    for name, phrases in ((n, registered(n)) for n in PAGES):
        text = page(name)[0]
        for phrase in phrases:
            assert phrase in text, f"{name} no longer prints {phrase!r}"
    pages = {q.page for q in QUOTED} | {n for n, _ in PRINTED} | {n for n, _ in NOT_MEASURED}
    assert pages <= set(PAGES)


@pytest.mark.parametrize("quoted", QUOTED, ids=lambda q: f"{q.page}: {q.phrase[:40]}")
def test_every_quoted_time_is_its_records_at_the_printed_precision(quoted):
    assert quoted.made() == quoted.phrase


@pytest.mark.parametrize("quoted", SUITE_QUOTED, ids=lambda q: f"{q.page}: {q.phrase[:40]}")
def test_the_suites_time_is_its_record(quoted):
    if os.environ.get("MSE2C_RECORD_TESTS") == "1":
        pytest.skip("this run rewrites results/tests/run.json as it ends")
    assert quoted.made() == quoted.phrase


@pytest.mark.parametrize("quoted, source", PENDING, ids=lambda q: getattr(q, "page", ""))
def test_a_pending_time_is_its_record_once_the_record_is_written(quoted, source):
    if not (ROOT / source).exists():
        pytest.skip(f"{source} is not written yet")
    assert quoted.made() == quoted.phrase


def test_a_page_that_gives_printed_times_says_they_have_no_record():
    for name in {n for n, _ in PRINTED}:
        text = page(name)[0]
        for saying in PRINTED_SAYS_SO[name]:
            assert saying in text, name
