"""The tutorial notebook: it runs top to bottom in quick mode, every assertion in it holding,
and the committed one, with the outputs of a full run, is a lesson whose prose and outputs agree."""

import re
from pathlib import Path

import nbformat
import numpy as np
import pytest

import notebook_run

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_tutorial_executes_in_quick_mode_without_error():
    """Run in a thread from the suite's start (tests/notebook_run.py); waited for here."""
    nb = nbformat.read(ROOT / "tutorial.ipynb", as_version=4)
    assert nb.cells[1].metadata.get("tags") == ["parameters"]
    assert 'QUICK = os.environ.get("MSE2C_QUICK") == "1"' in nb.cells[1].source
    nb = notebook_run.result()             # raises CellExecutionError on any error
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "quick mode" in text and "checks, worst error" in text


def test_committed_notebook_has_no_errors_warnings_or_timestamps():
    nb = nbformat.read(ROOT / "tutorial.ipynb", as_version=4)
    code = [cell for cell in nb.cells if cell.cell_type == "code"]
    counts = [cell.execution_count for cell in code]
    assert counts == list(range(1, len(code) + 1))          # one run, top to bottom, every cell
    assert "lesson mode" in code[0].outputs[0]["text"]
    for i, cell in enumerate(nb.cells):
        assert "execution" not in cell.metadata, f"cell {i} stores execution timestamps"
    outputs = [o for cell in code for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert not [o for o in outputs if o.output_type == "stream" and o.name == "stderr"]


def committed():
    return nbformat.read(ROOT / "tutorial.ipynb", as_version=4)


def outputs_text(cell):
    return "".join(o.get("text", "") for o in cell.get("outputs", []) if o.output_type == "stream")


def test_the_notebook_holds_a_lesson_a_course_can_use():
    """The model written down before the derivation, the sections in order, five exercises,
    each with a code and a written answer cell, a hidden solution of each (tagged, for the
    student's copy) and a check, and long output one click away."""
    nb = committed()
    headings = [line for cell in nb.cells if cell.cell_type == "markdown"
                for line in cell.source.splitlines() if line.startswith("## ")]
    assert [h.split(".")[0] for h in headings] == [f"## {i}" for i in range(1, 11)]
    model = next(c.source for c in nb.cells if c.source.startswith("## 2. The model, written down"))
    for equation in ("\\tag{1}", "\\tag{2}", "\\tag{3}", "\\tag{4}", "\\tag{5}", "\\tag{6}",
                     "\\tag{7}", "\\tag{8}", "L = L_{upper} + \\lambda_1 L_{consistency} + \\lambda_2 L_{stability}"):
        assert equation in model, equation
    tagged = {tag: [c for c in nb.cells if tag in c.metadata.get("tags", [])] for tag in ("answer", "solution")}
    for tag, cells in tagged.items():
        assert [c.cell_type for c in cells] == ["code", "markdown"] * 5, tag
    assert all("# your answer here" in c.source for c in tagged["answer"][::2])
    assert all("def solution_" in c.source for c in tagged["solution"][::2])
    assert all(c.source.startswith("**What a good answer says.**") for c in tagged["solution"][1::2])
    assert all(c.metadata["jupyter"]["source_hidden"] for c in tagged["solution"])
    table = next(c for c in nb.cells if c.source.startswith("print(f\"{'gradient':<78}"))
    assert table.metadata["jupyter"]["outputs_hidden"] and outputs_text(table).count("\n") > 60
    assert all(outputs_text(c).count("\n") <= 40 for c in nb.cells if c is not table)


def exercise_checks(nb):
    """(answer's name, the solution cell's source, the check cell's source) of each exercise."""
    cells = [c for c in nb.cells if c.cell_type == "code"]
    found = []
    for i, cell in enumerate(cells):
        if cell.metadata.get("jupyter", {}).get("source_hidden"):
            answer = cells[i - 1].source.split("def ")[1].split("(")[0]
            found.append((answer, cell.source, cells[i + 1].source))
    return found


def held_rollout(params, cfg, x, u, J, reevaluate=False, shift=1, sample=False):
    """Exercise 5's plausible wrong answers: A_t re-evaluated at each mean, the frame before
    the one predicted scored, or the rollout started from a sample of Q_phi(s_0)."""
    import mse2c
    z, logvar = mse2c.encode(params, cfg, x[:, 0])
    if sample:
        z = z + np.exp(0.5 * logvar) * np.random.default_rng(0).standard_normal(z.shape)
    A, B, o, _ = mse2c.transition_forward(params, cfg, z)
    losses = []
    for j in range(J):
        if reevaluate and j:
            A, B, o, _ = mse2c.transition_forward(params, cfg, z)
        z = np.einsum("nij,nj->ni", A, z) + np.einsum("nij,nj->ni", B, u[:, j]) + o
        logits = mse2c.decoder_forward(params, cfg, z)[0]
        target = x[:, j + shift]
        losses.append(np.mean(np.sum(np.logaddexp(0, logits) - target * logits, axis=1)))
    return np.array(losses)


def exercise_scope(name):
    """What a check cell reads besides the module: for exercise 5, part 6's ms-E2C(5) and the
    test split, here a small random model (any model's rollout must match evaluate's)."""
    from types import SimpleNamespace

    from scipy.special import expit

    import mse2c
    scope = {"np": np, "mse2c": mse2c, "expit": expit, name: lambda *args: None}
    if name == "my_jstep":
        cfg = mse2c.Config(K=5, x_dim=16, encoder_hidden=(6,), decoder_hidden=(6,),
                           transition_hidden=(5,), dtype="float64")
        rng = np.random.default_rng(3)
        params = {k: v + 0.5 * rng.standard_normal(v.shape)
                  for k, v in mse2c.init_params(cfg, rng).items()}
        test = SimpleNamespace(x=(rng.random((25, 11, 16)) < 0.5).astype(float),
                               u=rng.uniform(-3, 3, (25, 10, 2)))
        scope.update(models={"ms-E2C(5)": cfg}, states={"ms-E2C(5)": SimpleNamespace(params=params)},
                     data=SimpleNamespace(test=test))
    return scope


@pytest.mark.parametrize("wrong", [
    {"my_bernoulli_grad": lambda logits, s: 1 / (1 + np.exp(-logits))},          # forgot - s
    {"my_sigma2": lambda A, var, sigma_w: A @ A.T * var.sum() + sigma_w ** 2 * np.eye(2)},
    {"my_discrete_grad": lambda X, eps: np.sign(X)},                               # every row active
    {"my_discrete_grad": lambda X, eps: np.abs(np.sign(X)) * (np.abs(X).sum(1) - 1 + eps > 0)[:, None]},
    {"my_discrete_grad": lambda X, eps: np.sign(X) * (X.diagonal() + np.abs(X).sum(1)     # X_ii's mask
                                                      - np.abs(X.diagonal()) - 1 + eps > 0)[:, None]},
    {"my_discrete_grad": lambda X, eps: np.where(np.eye(len(X)), 1.0, np.sign(X))       # (8)'s diagonal
     * (np.abs(X).sum(1) - 1 + eps > 0)[:, None]},
    {"my_kl_grads": lambda m1, logvar1, m0, logvar0: (m1 - m0, 0.5 * (np.exp(logvar1) - 1))},
    {"my_jstep": lambda params, cfg, x, u, J: held_rollout(params, cfg, x, u, J, reevaluate=True)},
    {"my_jstep": lambda params, cfg, x, u, J: held_rollout(params, cfg, x, u, J, shift=0)},  # s_{j-1}
    {"my_jstep": lambda params, cfg, x, u, J: held_rollout(params, cfg, x, u, J, sample=True)},
])
def test_each_exercise_check_passes_the_solution_and_fails_a_wrong_answer(wrong):
    nb = committed()
    checks = {answer: (solution, check) for answer, solution, check in exercise_checks(nb)}
    assert len(checks) == 5
    pick = next(c.source for c in nb.cells if c.source.startswith("def pick("))
    (name, answer), = wrong.items()
    solution, check = checks[name]
    scope = exercise_scope(name)
    exec(pick, scope)
    exec(solution, scope)
    exec(check, scope)                               # no answer: the solution, which passes
    scope[name] = answer
    with pytest.raises(AssertionError):
        exec(check, scope)


# Numbers the prose quotes, each beside the outputs that print them: (prose, [outputs]).
# Every decimal number of a prose fragment must be in its outputs; spacing and line breaks
# are ignored on both sides.
PROSE_NUMBERS = [
    ("-1.637 and -1.063", ["eigenvalues of the continuous-stable matrix: [-1.637 -1.063]"]),
    ("Gershgorin loss 2.002", ["at the identity: Gershgorin loss 2.002, discrete 0.002"]),
    ("The discrete criterion barely touches it (0.002", ["discrete 0.002"]),
    ("`λ_1 = 8` for `K > 1` and 40 for E2C", ["E2C: lambda_1 = 40, lambda_2 = 1"]),
    ("`σ_w = 0.1`, `ε = 1e-3`", ["sigma_w = 0.1, eps = 0.001"]),
    ("**both started at `z' = z + 0.3 a`**",
     ["the transition started at z' = z + 0.3 a",
      "E2C: 12000 steps of 128 windows, Adam at lr 0.001 with a cosine decay to 1e-05, the transition held for 2000 steps"]),
    ("a median standard deviation of 0.166 for E2C and 0.270 for ms-E2C(5)",
     ["E2C: the encoder's standard deviation over every valid state, median 0.166",
      "ms-E2C(5): the encoder's standard deviation over every valid state, median 0.270"]),
    ("E2C's prior KL has nearly levelled off by the end (7.07 nats two thirds in, 7.31 at the end); "
     "ms-E2C(5)'s is still rising (11.07, then 12.14)",
     ["7.07 two thirds in, 7.31 at the end", "11.07 two thirds in, 12.14 at the end"]),
    ("both nearly affine (E2C's R² 0.987, ms-E2C(5)'s 0.990)",
     ["E2C 8.54 / 9.33 9.33 / 10.04 7.6 / 10.1 1.000, 0.987",
      "ms-E2C(5) 12.52 / 12.98 10.55 / 11.15 7.6 / 7.5 1.000, 0.990"]),
    ("one step ahead (12.98 against 9.33) and in state loss (12.52 against 8.54, where the paper "
     "has the two equal at 7.6)",
     ["E2C 8.54 / 9.33", "ms-E2C(5) 12.52 / 12.98 10.55 / 11.15 7.6 / 7.5"]),
    ("E2C's next state loss (10.04 against 10.1), and ms-E2C(3) ahead of E2C (8.97 / 9.71 "
     "against 9.33 / 10.04)", ["E2C 8.54 / 9.33 9.33 / 10.04 7.6 / 10.1", "ms-E2C(3) 8.97 / 9.71"]),
    ("(Global E2C's is 12.92 against 7.6), and ms-E2C's next state loss rises with K (9.71, "
     "11.15, 12.16)", ["Global E2C 12.92 / 13.31 7.6 / 10.6", "ms-E2C(3) 8.97 / 9.71",
                       "10.55 / 11.15", "ms-E2C(7) 11.64 / 12.16"]),
    ("every loss is lower: state losses of 6.15 to 7.27, at or below the paper's 7.3 to 7.7, and "
     "ms-E2C(3) and (5) ahead of E2C one step ahead (7.38 and 7.28 against 7.70)",
     ["E2C samples 9.34 / 10.04 means 6.65 / 7.70", "means 6.19 / 7.38",
      "ms-E2C(5) samples 10.49 / 11.09 means 6.15 / 7.28", "means 7.27 / 8.24 paper 7.7 / 6.3",
      "ms-E2C(3) samples 8.92 / 9.67 means 6.19 / 7.38 paper 7.3 / 8.7"]),
    ("the paper's fall to 6.3 at K = 7 does not come (8.24)",
     ["ms-E2C(7) samples 11.55 / 12.07 means 7.27 / 8.24 paper 7.7 / 6.3"]),
    ("keep ms-E2C(5)'s and (7)'s maps right (3 and 3 of 3) but not ms-E2C(3)'s (1 of 3) nor "
     "E2C's (2 of 3)", ["E2C 3 / 2, ms-E2C(3) 3 / 1, ms-E2C(5) 3 / 3, ms-E2C(7) 3 / 3"]),
    ("E2C's loss has grown to 42.3 nats and ms-E2C(5)'s only to 18.0",
     ["E2C: 10 steps ahead, 42.3 nats", "ms-E2C(5): 10 steps ahead, 18.0 nats"]),
    ("the two stay close (15.6 and 16.8)", ["E2C: 10 steps ahead, 42.3 nats with A_t, B_t, "
     "o_t held, 15.6", "ms-E2C(5): 10 steps ahead, 18.0 nats with A_t, B_t, o_t held, 16.8"]),
    ("the maps that form are unfolded (0.98) but not yet straight (R² 0.83 to 0.86)",
     ["freeze, discrete 1800 steps 0.98 0.86", "freeze, gershgorin 1800 steps 0.98 0.83",
      "freeze, none 1800 steps 0.98 0.85"]),
    ("alike (median ρ 0.984, 0.984, 0.985), just inside the unit circle where Planar's "
     "translations want it, and the losses are within a nat (33.19, 32.80, 32.30)",
     ["freeze, discrete 1800 steps 0.98 0.86 0.984 0% 100% 1.973 0.000 33.19",
      "freeze, gershgorin 1800 steps 0.98 0.83 0.984 0% 100% 1.973 0.000 32.80",
      "freeze, none 1800 steps 0.98 0.85 0.985 0% 100% 1.974 0.000 32.30"]),
    ("median Gersh loss 1.973 with the term, 1.974 without",
     ["freeze, gershgorin 1800 steps 0.98 0.83 0.984 0% 100% 1.973",
      "freeze, none 1800 steps 0.98 0.85 0.985 0% 100% 1.974"]),
    ("even with the freeze (R² 0.02, state loss 52.76",
     ["freeze, gershgorin, λ2 = 100 1800 steps 0.52 0.02 0.287 100% 100% 0.000 0.000 52.76 52.72 no map: collapsed"]),
    ("the run collapses too (R² 0.01, 52.80 nats)",
     ["no freeze, gershgorin 1800 steps 0.51 0.01 0.470 0% 100% 0.931 0.000 52.80 52.72 no map: collapsed"]),
]


def squashed(text):
    """text with every run of spaces and line breaks one space."""
    return " ".join(text.split())


def numbers(text):
    """The decimal numbers in text, whole: "17.62" holds 17.62, not 7.6."""
    return re.findall(r"-?\d+\.\d+", text)


def test_numbers_are_matched_whole():
    assert "7.6" not in numbers("E2C 17.62 / 7.65") and "7.65" in numbers("E2C 17.62 / 7.65")


def test_the_numbers_the_prose_quotes_are_those_its_cells_print():
    nb = committed()
    prose = squashed("\n".join(c.source for c in nb.cells if c.cell_type == "markdown"))
    printed = squashed("\n".join(outputs_text(c) for c in nb.cells if c.cell_type == "code"))
    for words, outputs in PROSE_NUMBERS:
        assert squashed(words) in prose, words
        for output in outputs:
            assert squashed(output) in printed, output
        for number in re.findall(r"-?\d+\.\d+", words):
            assert any(number in numbers(output) for output in outputs), (number, words)


def test_the_results_cell_shows_the_readme_table_as_committed():
    """The notebook's Table 1 beside the paper prints the state and next state losses of
    today's results/table1/table1.json (the README's Table 1): remaking Table 1 with other
    numbers means running the notebook again."""
    import json
    table = json.loads((ROOT / "results" / "table1" / "table1.json").read_text())
    cell = next(c for c in committed().cells if c.cell_type == "code" and "PAPER = {" in c.source)
    first_table = outputs_text(cell).split("\n\n")[0].splitlines()
    for name in ("Non-linear E2C", "Global E2C", "E2C", "ms-E2C(3)", "ms-E2C(5)", "ms-E2C(7)"):
        line, = [line for line in first_table if re.match(re.escape(name) + r"\s+\d", line)]
        row = table[name]
        readme = [f"{row[key]['mean']:.2f}" for key in ("state_loss", "next_state_loss")]
        pairs = re.findall(r"(-?\d+\.\d+) / +(-?\d+\.\d+)", line)   # ..., README's, paper's
        assert list(pairs[-2]) == readme and len(pairs) in (2, 3), name


def test_the_students_copy_holds_no_solution_and_its_checks_fail_on_the_blanks(tmp_path):
    """The command the notebook gives makes the copy; every check cell of it, run on the
    blank answers, stops with "no answer yet"."""
    import shlex
    import subprocess
    import sys
    nb = committed()
    intro = next(c.source for c in nb.cells if c.source.startswith("## 9. Exercises"))
    command, = [line.strip() for line in intro.splitlines() if line.strip().startswith("jupyter nbconvert")]
    words = shlex.split(command)
    assert words[:3] == ["jupyter", "nbconvert", "tutorial.ipynb"]
    (tmp_path / "tutorial.ipynb").write_text((ROOT / "tutorial.ipynb").read_text())
    subprocess.run([sys.executable, "-m", "jupyter", *words[1:]], cwd=tmp_path, check=True,
                   capture_output=True)
    student = nbformat.read(tmp_path / "tutorial-student.ipynb", as_version=4)
    assert len(student.cells) == len(nb.cells) - 10
    assert not any("solution" in c.metadata.get("tags", []) or "def solution_" in c.source
                   or c.source.startswith("**What a good answer says.**") for c in student.cells)
    assert not any(c.get("outputs") for c in student.cells if c.cell_type == "code")
    pick = next(c.source for c in student.cells if c.source.startswith("def pick("))
    names = [c.source.split("def ")[1].split("(")[0] for c in student.cells
             if "# your answer here" in c.source]
    checks = [c.source for c in student.cells if c.cell_type == "code" and "pick(my_" in c.source]
    assert len(names) == len(checks) == 5
    for name, check in zip(names, checks):
        scope = exercise_scope(name)
        exec(pick, scope)
        with pytest.raises(AssertionError, match="no answer yet"):
            exec(check, scope)
