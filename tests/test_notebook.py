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
    assert "full mode" in code[0].outputs[0]["text"]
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
    """The model written down before the derivation, the sections in order, four exercises,
    each with an answer cell, a hidden solution and a check, and long output one click away."""
    nb = committed()
    headings = [line for cell in nb.cells if cell.cell_type == "markdown"
                for line in cell.source.splitlines() if line.startswith("## ")]
    assert [h.split(".")[0] for h in headings] == [f"## {i}" for i in range(1, 10)]
    model = next(c.source for c in nb.cells if c.source.startswith("## 2. The model, written down"))
    for equation in ("\\tag{1}", "\\tag{2}", "\\tag{3}", "\\tag{4}", "\\tag{5}", "\\tag{6}",
                     "\\tag{7}", "\\tag{8}", "L = L_{upper} + \\lambda_1 L_{consistency} + \\lambda_2 L_{stability}"):
        assert equation in model, equation
    solutions = [c for c in nb.cells if c.metadata.get("jupyter", {}).get("source_hidden")]
    assert len(solutions) >= 4 and all("def solution_" in c.source for c in solutions)
    answers = [c for c in nb.cells if c.cell_type == "code" and "# your answer here" in c.source]
    assert len(answers) == len(solutions)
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
])
def test_each_exercise_check_passes_the_solution_and_fails_a_wrong_answer(wrong):
    from scipy.special import expit

    import mse2c
    nb = committed()
    checks = {answer: (solution, check) for answer, solution, check in exercise_checks(nb)}
    assert len(checks) == 4
    pick = next(c.source for c in nb.cells if c.source.startswith("def pick("))
    (name, answer), = wrong.items()
    solution, check = checks[name]
    scope = {"np": np, "mse2c": mse2c, "expit": expit, name: lambda *args: None}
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
    ("starting at `z' = z + 0.15 a` and **held there for the first 2000 steps**",
     ["started at z' = z + 0.15 a, held there for 2000 steps"]),
    ("E2C's is bent into a fan (R² 0.971), ms-E2C(5)'s is nearly affine (R² 0.990)",
     ["E2C 12.05 / 12.55 9.33 / 10.04 7.6 / 10.1 1.000, 0.971",
      "ms-E2C(5) 12.89 / 13.33 10.55 / 11.15 7.6 / 7.5 1.000, 0.990"]),
    ("one step ahead (13.33 against 12.55) and in state loss (12.89 against 12.05, where the "
     "paper has the two equal at 7.6)",
     ["E2C 12.05 / 12.55", "ms-E2C(5) 12.89 / 13.33 10.55 / 11.15 7.6 / 7.5"]),
    ("E2C's next state loss (10.04 against 10.1), and ms-E2C(3) ahead of E2C (8.97 / 9.71 "
     "against 9.33 / 10.04)", ["E2C 12.05 / 12.55 9.33 / 10.04 7.6 / 10.1", "ms-E2C(3) 8.97 / 9.71"]),
    ("(Global E2C's is 12.92 against 7.6), and ms-E2C's next state loss rises with K (9.71, "
     "11.15, 12.16)", ["Global E2C 12.92 / 13.31 7.6 / 10.6", "ms-E2C(3) 8.97 / 9.71",
                       "10.55 / 11.15", "ms-E2C(7) 11.64 / 12.16"]),
    ("to state losses in the paper's range (6.15 to 7.27) and ms-E2C(3) and (5) ahead of E2C "
     "one step ahead (7.38 and 7.28 against 7.70)",
     ["E2C samples 9.34 / 10.04 means 6.65 / 7.70", "means 6.19 / 7.38",
      "ms-E2C(5) samples 10.49 / 11.09 means 6.15 / 7.28", "means 7.27 / 8.24"]),
    ("it does not reproduce the paper's fall to 6.3 at K = 7 (8.24)",
     ["ms-E2C(7) samples 11.55 / 12.07 means 7.27 / 8.24 paper 7.7 / 6.3"]),
    ("E2C's loss has grown to 31.0 nats and ms-E2C(5)'s only to 18.4",
     ["E2C: 10 steps ahead, 31.0 nats", "ms-E2C(5): 10 steps ahead, 18.4 nats"]),
    ("the two stay close (16.8 and 17.0)", ["E2C: 10 steps ahead, 31.0 nats with A_t, B_t, "
     "o_t held, 16.8", "ms-E2C(5): 10 steps ahead, 18.4 nats with A_t, B_t, o_t held, 17.0"]),
    ("learns the map (R² 0.989 and 0.990) and leaves the plateau (state loss 22.33 with the "
     "discrete criterion, 21.83 with the paper's term",
     ["freeze, discrete 3000 steps 0.989 0.981 0% 100% 1.964 0.000 22.33",
      "freeze, gershgorin 3000 steps 0.990 0.981 0% 100% 1.963 0.000 21.83"]),
    ("(52.76 nats, the same for all four)",
     ["gershgorin 3000 steps 0.001 0.327 0% 100% 0.584 0.000 52.76",
      "discrete 3000 steps 0.006 0.595 0% 100% 1.082 0.000 52.76",
      "none 3000 steps 0.007 0.588 0% 100% 1.068 0.000 52.76",
      "gershgorin, λ2 = 100 3000 steps 0.047 0.170 100% 100% 0.000 0.000 52.76"]),
    ("(R² 0.047 at most)", ["gershgorin, λ2 = 100 3000 steps 0.047"]),
    ("median Gersh loss 1.963 with the term, 1.964 without",
     ["freeze, discrete 3000 steps 0.989 0.981 0% 100% 1.964",
      "freeze, gershgorin 3000 steps 0.990 0.981 0% 100% 1.963"]),
    ("(here the first 1000 steps, a third of the run)",
     ["3000 steps of 64 windows each, the freeze 1000 steps where there is one"]),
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
