"""The documents and the committed results: every command they give still parses, every
link points to a file of the repository, and no tracked file tells the history of the work."""

import io
import json
import re
import shlex
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest

import control
import planar
from lab import runs
from lab.cli import _build_parser, _check_values, _passed_on
from mse2c import EVAL_NAMES

ROOT = Path(__file__).resolve().parent.parent
DOCUMENTS = [ROOT / "README.md", ROOT / "results" / "README.md",
             *sorted((ROOT / "docs").glob("*.md"))]


def tracked_files():
    listed = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode != 0:
        pytest.skip("not a git checkout")
    return [ROOT / name for name in listed.stdout.split()]


def command_words(line):
    """A shell line -> (the variables it sets before its command, the command's words):
    "OPENBLAS_CORETYPE=Haswell python mse2c.py main" -> ({"OPENBLAS_CORETYPE": "Haswell"},
    ["python", "mse2c.py", "main"])."""
    words, env = shlex.split(line), {}
    while words and "=" in words[0] and words[0].split("=")[0].isidentifier():
        name, _, value = words.pop(0).partition("=")
        env[name] = value
    return env, words


def parses(command):
    """Whether `python mse2c.py ...` (after the variables it sets, if any) is a command line
    the command line accepts before any work: its parser, the options table1 passes on to
    train, and the values the model's own checks refuse (as `lab.cli.main` checks them)."""
    words = command_words(command)[1]
    assert words[:2] == ["python", "mse2c.py"], command
    parser = _build_parser()
    try:
        args, rest = parser.parse_known_args(words[2:] or ["main"])
        if args.command == "table1":
            args.train_args, args.train_options = _passed_on(parser.commands["train"], rest,
                                                             args.parts)
        elif rest:
            parser.error(f"unrecognized arguments: {' '.join(rest)}")
        if args.command in ("train", "table1"):
            _check_values(parser, args)
    except SystemExit as stop:
        return stop.code == 0
    return True


def test_parses_refuses_an_option_that_does_not_exist(capsys):
    assert parses("python mse2c.py train --K 5 --steps 10")
    assert not parses("python mse2c.py train --K 5 --no-such-option 1")
    assert not parses("python mse2c.py train --K 0")
    assert not parses("python mse2c.py train --steps 0")
    assert parses("python mse2c.py table1 --parts mean --lr 3e-4")
    assert not parses("python mse2c.py table1 --seed 3")
    assert not parses("python mse2c.py spread --seeds held-in")
    assert parses("python mse2c.py spread --seeds held-out")
    assert parses("OPENBLAS_CORETYPE=Haswell OPENBLAS_NUM_THREADS=1 python mse2c.py train --K 5")
    assert command_words("A=1 B='x y' python mse2c.py main") == (
        {"A": "1", "B": "x y"}, ["python", "mse2c.py", "main"])


def test_every_committed_command_still_parses():
    commands = sorted(ROOT.glob("results/**/command.txt"))
    assert len(commands) >= 20
    for path in commands:
        lines = path.read_text().splitlines()
        assert len(lines) == 1, f"{path}: one command, nothing else"
        assert parses(lines[0]), f"{path}: {lines[0]}"


def test_every_command_the_documents_give_still_parses():
    found = 0
    for path in DOCUMENTS:
        for line in path.read_text().splitlines():
            match = re.search(r"(python mse2c\.py(?: [^`#|\[>]*)?)", line)
            if match and "<" not in match.group(1) and "..." not in match.group(1):
                found += 1
                assert parses(match.group(1).strip()), f"{path.name}: {match.group(1)}"
    assert found >= 10


def test_every_link_and_cited_document_exists():
    for path in DOCUMENTS:
        for target in re.findall(r"\]\(([^)#\s]+)", path.read_text()):
            if not target.startswith("http"):
                assert (path.parent / target).exists(), f"{path.name} links to {target}"
    for path in [ROOT / "mse2c.py", ROOT / "control.py", ROOT / "planar.py",
                 *sorted((ROOT / "lab").glob("*.py")), ROOT / "tutorial.ipynb", *DOCUMENTS]:
        for cited in re.findall(r"\b((?:docs|results)/[\w./-]+\.(?:md|png|json|sh))", path.read_text()):
            assert (ROOT / cited).exists(), f"{path.name} cites {cited}"
        assert "REFERENCE.md" not in path.read_text(), f"{path.name} cites a file outside"


HISTORY = re.compile(r"\bissues? #?\d+|\bcommit [0-9a-f]{7}|\bby hand\b|\b20\d\d-\d\d-\d\d\b"
                     r"|\bsessions?\b|\bsitting\b|\bthe first Table 1\b", re.IGNORECASE)


def test_no_tracked_file_tells_the_history_of_the_work():
    here = Path(__file__).resolve()
    for path in tracked_files():
        if path == here or not path.is_file() or path.suffix in (".png", ".npz"):
            continue
        text = path.read_text(errors="replace")
        if path.suffix == ".ipynb":      # prose and code, not the outputs' pictures
            text = "\n".join(line for line in text.splitlines() if "image/png" not in line)
        hit = HISTORY.search(text)
        assert hit is None, f"{path.relative_to(ROOT)}: {text[max(0, hit.start() - 60):hit.end() + 60]!r}"


def test_no_tracked_file_is_a_link_or_a_default_output():
    """A clone is self-contained: no symbolic link (git mode 120000) into one machine's
    folders, and nothing under the folders the commands write by default (data/, runs/)."""
    listed = subprocess.run(["git", "ls-files", "-s"], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode != 0:
        pytest.skip("not a git checkout")
    entries = [line.split(maxsplit=3) for line in listed.stdout.splitlines()]
    assert len(entries) >= 50
    links = [name for mode, _, _, name in entries if mode == "120000"]
    assert links == []
    outputs = [name for *_, name in entries if name.split("/")[0] in ("data", "runs")]
    assert outputs == []


def test_the_readmes_tables_give_the_committed_numbers():
    """Every row of the README's Table 1 (state / next state loss, ours and the public
    protocol's, right maps) is results/table1/table1.json's, and every row of its default
    parts is in it (the untested causes' rows are docs/results.md's, held below); the main
    job's rows are results/main/metrics.json's."""
    readme = (ROOT / "README.md").read_text()
    pair = r"(\d+\.\d\d) / (\d+\.\d\d)"
    rows = re.findall(rf"^\| ([^|]+?) \| {pair} \| {pair} \| (\d+) of (\d+) \|", readme, re.M)
    table = json.loads((ROOT / "results" / "table1" / "table1.json").read_text())
    default = {row.name for row in runs.table1_rows()}
    assert [row[0] for row in rows] == [name for name in table if name in default]
    for name, *printed in rows:
        row = table[name]
        assert printed == [f"{row[key]['mean']:.2f}" for key in EVAL_NAMES] + [
            str(row["right_maps"]), str(row["runs"])], name
    main = json.loads((ROOT / "results" / "main" / "metrics.json").read_text())
    spread = r"(\d+\.\d\d) ± (\d+\.\d\d)"
    rows = re.findall(rf"^\| ([^|]+?) \| {spread} \| {spread} \| (\d\.\d{{3}}) \| (\d\.\d{{3}}) \|",
                      readme, re.M)
    assert [row[0] for row in rows] == list(main)
    for name, *printed in rows:
        row = main[name]
        assert printed == [f"{row[key][part]:.2f}" for key in EVAL_NAMES[:2]
                           for part in ("mean", "std")] + [
            f"{row[key]['mean']:.3f}" for key in ("unfolded", "affine_r2")], name


def committed_plan(rows, seeds, steps, out, train_options=None, tasks=control.TASKS,
                   kernel=None, threads=1):
    """_plan of a documented command over the committed records (no checkpoints in a clone),
    which it must never remove: a record `_plan` would train again fails the test instead."""
    args = SimpleNamespace(data_n=planar.DATA_N, data_dir="data", train_args=[],
                           train_options=train_options or {})

    def kept(folder):
        raise AssertionError(f"{folder}: a committed record would be removed and trained again")

    real, runs._remove_record = runs._remove_record, kept
    try:
        return runs._plan(rows, seeds, steps, ROOT / out, args, tasks, stream=io.StringIO(),
                          kernel=kernel, threads=threads)
    finally:
        runs._remove_record = real


def test_table1_is_made_again_from_the_committed_records_without_training():
    """`python mse2c.py table1 --seeds 3 --parts <every part> --out results/table1` on a
    clone: every model's record is whole and of the training the command asks for, so no
    worker runs; the table made from the records is the committed table1.json (the command
    its run.json names), and seed 0's of the default parts the committed
    results/table1/seed0/table1.json."""
    every = runs.table1_rows(tuple(runs.TABLE1_PARTS))
    plan = committed_plan(every, [0, 1, 2], 9000, "results/table1")
    assert (plan.runs, plan.trains) == ([], False)
    table = json.loads(json.dumps(runs._aggregate(every, plan.folders)))
    assert table == json.loads((ROOT / "results" / "table1" / "table1.json").read_text())
    run = json.loads((ROOT / "results" / "table1" / "run.json").read_text())
    assert run["parts"] == list(runs.TABLE1_PARTS) and run["seeds"] == [0, 1, 2]
    rows = runs.table1_rows()
    seed0 = committed_plan(rows, [0], 9000, "results/table1")
    assert seed0.runs == []
    assert json.loads(json.dumps(runs._aggregate(rows, seed0.folders))) == json.loads(
        (ROOT / "results" / "table1" / "seed0" / "table1.json").read_text())


def test_the_untested_causes_table_gives_the_committed_records():
    """docs/results.md's table of Table 1's untested causes: each row the seed-0 record of
    its model (`table1`'s folder of that name), its steps, both protocols' losses, the map
    and the minutes; every committed record of the causes' parts has its row, and its
    training is the one `table1 --parts ...` asks for."""
    text = (ROOT / "docs" / "results.md").read_text()
    section = text[text.index("### Table 1's untested causes"):]
    number = r"(\d+\.\d\d)"
    rows = re.findall(rf"^\| ([^|]+?) \| (\d+) \| {number} / {number} \| {number} / {number} \| "
                      r"(\d\.\d{3}), (\d\.\d{3}) \| (\d+) \|$", section, re.M)
    causes = [row.name for part in ("length", "recipe", "marginal")
              for row in runs.TABLE1_PARTS[part]]
    committed = [n for n in causes
                 if (ROOT / "results" / "table1" / f"{runs._slug(n)}-seed0" / "metrics.json").exists()]
    assert committed and set(committed) <= {row[0] for row in rows}
    for name, steps, *printed, minutes in rows:
        m = json.loads((ROOT / "results" / "table1" / f"{runs._slug(name)}-seed0" /
                        "metrics.json").read_text())
        assert [steps, *printed, minutes] == [str(m["steps"])] + [
            f"{m[k]['mean']:.2f}" for k in ("state_loss", "next_state_loss", "state_loss_public",
                                             "next_state_loss_public")] + [
            f"{m['unfolded']:.3f}", f"{m['affine_r2']:.3f}", f"{m['seconds'] / 60:.0f}"], name
    along = re.findall(r"^\| ([^|]+?, long) \| (\d+\.\d\d) \| (\d+\.\d\d) \| (\d+\.\d\d) \| "
                       r"(\d+\.\d\d) \| (\d+\.\d\d) \|$", section, re.M)
    assert {name for name, *_ in along} == {n for n in committed if n.endswith(", long")}
    for name, *printed in along:
        evals = json.loads((ROOT / "results" / "table1" / f"{runs._slug(name)}-seed0" /
                            "figures.json").read_text())["evals"]
        at = dict(zip(evals["step"], evals["next_state_loss"]))
        assert printed == [f"{at[step]:.2f}" for step in (9000, 18000, 27000, 36000, 45000)], name
    plan = committed_plan(runs.table1_rows(("length", "recipe", "marginal")), [0], 9000,
                          "results/table1")
    trained = {folder.name for _, folder, _, _ in plan.runs}
    assert not trained & {f"{runs._slug(n)}-seed0" for n in committed}


def test_the_recipe_at_table1s_length_is_the_first_fifth_of_the_long_one():
    """The public recipe has no schedule (`--reference`), so its model at Table 1's 9000
    steps is, under one BLAS kernel, the long one's after 9000 steps, bit for bit: every
    evaluation of its record is the long record's at the same step, for every recipe row
    the length part holds."""
    long_rows = [row.name for row in runs.TABLE1_PARTS["recipe"]
                 if f"{row.name}, long" in {r.name for r in runs.TABLE1_PARTS["length"]}]
    assert long_rows
    for name in long_rows:
        a, b = (json.loads((ROOT / "results" / "table1" / f"{runs._slug(n)}-seed0" /
                            "figures.json").read_text())["evals"] for n in (name, f"{name}, long"))
        assert a["step"][-1] == 9000 and b["step"][-1] == 45000, name
        assert {key: b[key][:len(a["step"])] for key in a} == a, name


def test_the_main_jobs_table_is_made_from_its_committed_records():
    """results/main's records are of the main job's training (its rows, seed 0: ms-E2C(5)
    7500 steps, E2C 12000), and its metrics.json is their table."""
    plan = committed_plan(runs.MAIN_ROWS, [0], runs.MAIN_STEPS, "results/main", tasks=None)
    assert (plan.runs, plan.trains) == ([], False)
    table = json.loads(json.dumps(runs._aggregate(runs.MAIN_ROWS, plan.folders)))
    assert table == json.loads((ROOT / "results" / "main" / "metrics.json").read_text())


def test_each_committed_models_command_makes_its_record_again():
    """The command.txt of every model of Table 1 and the main job is `train` with the very
    training its metrics.json names, and names its own folder; where it sets the BLAS kernel
    and threads (`runs.command_line`), they are those its record names, and where it holds
    numpy to narrower SIMD kernels, its record names those it ran, if it names any."""
    folders = sorted(p.parent for p in ROOT.glob("results/*/*/metrics.json")
                     if p.parts[-3] in ("table1", "main") and p.parent.name != "seed0")
    assert len(folders) >= 46
    parser = _build_parser().commands["train"]
    for folder in folders:
        env, words = command_words((folder / "command.txt").read_text())
        assert words[:3] == ["python", "mse2c.py", "train"], folder
        args = parser.parse_args(words[3:])
        metrics = json.loads((folder / "metrics.json").read_text())
        if env.pop("NPY_DISABLE_CPU_FEATURES", None):
            assert metrics["machine"].get("simd", "X86_V3") == "X86_V3", folder
        if env:
            blas = metrics["machine"]["blas"]
            assert env == {"OPENBLAS_CORETYPE": blas["kernel"],
                           "OPENBLAS_NUM_THREADS": str(blas["threads"])}, folder
        assert runs.training_of(vars(args)) == runs.Training.of_record(metrics["training"]), folder
        assert Path(args.out) == folder.relative_to(ROOT), folder
        assert args.analysis == (folder / "analysis.json").exists(), folder


def test_the_spreads_records_are_of_the_main_jobs_training_and_right_with_margin():
    """`python mse2c.py spread` on a clone trains nothing: every committed record of
    results/spread is whole, of the main job's training (its rows, E2C at 1.6 times the
    steps, seeds 0 to 9) and made under its kernel with its threads, as spread's plan asks;
    and every map is right with margin (unfolded and affine R² of at least 0.97), as the
    README says. So are the records of seed 0 at two BLAS threads
    (`spread --seeds 1 --threads 2 --jobs 1 --out results/spread/two-threads`)."""
    for out, seeds, threads in (("results/spread", range(10), 1),
                                ("results/spread/two-threads", [0], 2)):
        for kernel in runs.SPREAD_KERNELS:
            plan = committed_plan(runs.MAIN_ROWS, list(seeds), runs.MAIN_STEPS,
                                  f"{out}/{kernel}", tasks=None, kernel=kernel, threads=threads)
            assert (plan.runs, plan.trains) == ([], False), (out, kernel)
            for folders in plan.folders.values():
                for folder in folders:
                    metrics = json.loads((folder / "metrics.json").read_text())
                    assert metrics["machine"]["blas"] == {**metrics["machine"]["blas"],
                                                          "kernel": kernel, "threads": threads}
                    assert min(metrics["unfolded"], metrics["affine_r2"]) >= 0.97, folder


def test_the_kernels_table_gives_the_committed_records():
    """docs/results.md's table of Table 1's claims with the least margin under each kernel
    (`./results/kernels/run.sh`): a row for every model of results/kernels, each cell the
    state / next state loss and affine R² of its record, the first Table 1's seed 0; each
    record made under its kernel with one thread; every map right, as the page says, and the
    losses' moves between a model's three runs the page's range."""
    text = (ROOT / "docs" / "results.md").read_text()
    section = text[text.index("## Under another BLAS kernel"):]
    cell = r"(\d+\.\d\d) / (\d+\.\d\d), (\d\.\d{3})"
    rows = re.findall(rf"^\| ([^|]+?), seed 0 \| {cell} \| {cell} \| {cell} \|$", section, re.M)
    kernels = ("Haswell", "Sandybridge")
    made = {p.parent.name for k in kernels
            for p in (ROOT / "results" / "kernels" / k).glob("*-seed0/metrics.json")}
    assert {f"{runs._slug(name)}-seed0" for name, *_ in rows} == made and len(made) >= 2
    moves = {name: max(max(map(float, printed[k::3])) - min(map(float, printed[k::3]))
                       for k in (0, 1)) for name, *printed in rows}
    low, high = min(moves, key=moves.get), max(moves, key=moves.get)
    assert (f"The losses move by {moves[low]:.2f} ({low}) to {moves[high]:.2f} nats ({high}) "
            "between the three runs of a model") in " ".join(section.split())
    for name, *printed in rows:
        folders = [ROOT / "results" / "table1" / f"{runs._slug(name)}-seed0"] + [
            ROOT / "results" / "kernels" / k / f"{runs._slug(name)}-seed0" for k in kernels]
        for i, folder in enumerate(folders):
            metrics = json.loads((folder / "metrics.json").read_text())
            assert printed[3 * i:3 * i + 3] == [f"{metrics['state_loss']['mean']:.2f}",
                                                f"{metrics['next_state_loss']['mean']:.2f}",
                                                f"{metrics['affine_r2']:.3f}"], (name, folder)
            assert runs._right(metrics), folder
            if i:
                assert metrics["machine"]["blas"]["kernel"] == kernels[i - 1]
                assert metrics["machine"]["blas"]["threads"] == 1
            assert runs.Training.of_record(metrics["training"]) == runs.Training.of_record(
                json.loads((folders[0] / "metrics.json").read_text())["training"]), folder


KERNELS_SECTION = ("## Under another BLAS kernel", "## The stability")
CELL = r"(\d+\.\d\d) / (\d+\.\d\d), (\d\.\d{3})"      # state / next state loss, affine R²


def kernel_runs(part, name, seed, printed):
    """The Table 1 record of a model and seed and its records in results/kernels/<part>/ under
    Haswell and Sandybridge, checked against a row's printed cells (three a record), each
    of the Table 1 record's training, those made under their kernel with one thread."""
    folders = [ROOT / "results" / "table1" / f"{runs._slug(name)}-seed{seed}"] + [
        ROOT / "results" / "kernels" / part / k / f"{runs._slug(name)}-seed{seed}"
        for k in ("Haswell", "Sandybridge")]
    records = [json.loads((f / "metrics.json").read_text()) for f in folders]
    for i, m in enumerate(records):
        assert printed[3 * i:3 * i + 3] == [f"{m['state_loss']['mean']:.2f}",
                                            f"{m['next_state_loss']['mean']:.2f}",
                                            f"{m['affine_r2']:.3f}"], folders[i]
        assert runs.Training.of_record(m["training"]) == runs.Training.of_record(
            records[0]["training"]), folders[i]
        if i:
            assert m["machine"]["blas"] == {**m["machine"]["blas"], "threads": 1,
                                            "kernel": folders[i].parent.name}, folders[i]
    return records


def kernels_section():
    text = (ROOT / "docs" / "results.md").read_text()
    return text[text.index(KERNELS_SECTION[0]):text.index(KERNELS_SECTION[1])]


def test_the_samples_order_is_made_again_under_both_kernels():
    """docs/results.md's table of Table 1's order with the samples decoded, ms-E2C(3) ahead of
    E2C (`./results/kernels/order.sh`): a row per model and seed 0, 1, 2, the cells its Table
    1 record's and its Haswell and Sandybridge records' state / next state loss and affine
    R², those made under their kernel with one thread, of the same training; and ms-E2C(3)
    ahead on both losses on every seed under every kernel, by the margins the page gives."""
    section, order = kernels_section(), ROOT / "results" / "kernels" / "order"
    rows = re.findall(rf"^\| (E2C|ms-E2C\(3\)) \| (\d) \| {CELL} \| {CELL} \| {CELL} \|$",
                      section, re.M)
    made = {(p.parent.parent.name, p.parent.name) for p in order.glob("*/*/metrics.json")}
    assert {(k, f"{runs._slug(name)}-seed{s}") for name, s, *_ in rows
            for k in ("Haswell", "Sandybridge")} == made and len(rows) == 6
    losses = {}
    for name, seed, *printed in rows:
        for i, m in enumerate(kernel_runs("order", name, seed, printed)):
            assert runs._right(m) and m["unfolded"] == 1.0, (name, seed)   # "every map unfolded"
            losses[name, seed, i] = [m[k]["mean"] for k in ("state_loss", "next_state_loss")]
    leads = [losses["E2C", seed, i][k] - losses["ms-E2C(3)", seed, i][k]
             for (name, seed, i) in losses if name == "E2C" for k in (0, 1)]
    moves = [abs(losses[name, seed, 1][k] - losses[name, seed, 2][k])
             for (name, seed, i) in losses if i == 1 for k in (0, 1)]
    assert min(leads) > 0, leads
    assert "ms-E2C(3) stays ahead of E2C on both losses on every seed under every kernel, by " \
           "{:.2f} to {:.2f} nats (Table 1's records counted); the kernel moves each loss by at " \
           "most {:.2f}".format(min(leads), max(leads), max(moves)) in " ".join(section.split())


def test_the_consistency_parts_maps_are_made_again_under_both_kernels():
    """docs/results.md's table of the consistency part's maps (`./results/kernels/consistency.sh`):
    ms-E2C(7) and ms-E2C(3) with the means decoded at lambda_1 = 40 / K and at 8, a row per
    model and seed, the cells its Table 1 record's and its Haswell and Sandybridge records',
    those made under their kernel with one thread, of the same training; and which maps tear,
    as the page says."""
    section, part = kernels_section(), ROOT / "results" / "kernels" / "consistency"
    rows = re.findall(rf"^\| (ms-E2C\([37]\), mean[^|]*?) \| (\d) \| {CELL} \| {CELL} \| "
                      rf"{CELL} \|$", section, re.M)
    made = {(p.parent.parent.name, p.parent.name) for p in part.glob("*/*/metrics.json")}
    assert {(k, f"{runs._slug(name)}-seed{s}") for name, s, *_ in rows
            for k in ("Haswell", "Sandybridge")} == made and len(rows) == 7
    right = {(name, int(seed)): [runs._right(m) for m in kernel_runs("consistency", name, seed,
                                                                     printed)]
             for name, seed, *printed in rows}
    c7, c3 = "ms-E2C(7), mean, consistency 40", "ms-E2C(3), mean, consistency 40"
    assert right[c7, 2] == [False] * 3 and right["ms-E2C(7), mean", 2] == [True, False, True]
    assert right[c3, 0] == [True, False, True] and right[c3, 1] == right[c3, 2] == [True] * 3
    assert right["ms-E2C(3), mean", 1] == right["ms-E2C(3), mean", 2] == [False] * 3
    said = " ".join(section.split())
    assert ("At K = 7, lambda_1 = 40 / 7 tears seed 2's map under every kernel; at 8 it is "
            "right under Sandybridge and in Table 1's record but torn under Haswell") in said
    torn = json.loads((part / "Haswell" / f"{runs._slug(c3)}-seed0/metrics.json").read_text())
    assert ("At K = 3, 8 tears seeds 1 and 2 under every kernel, and 40 / 3 keeps them right "
            "under every kernel, but tears seed 0 under Haswell "
            f"(R² {torn['affine_r2']:.3f})") in said


def test_the_maps_the_kernel_moved_are_table_1s_models_under_skylakex():
    """docs/results.md: the two maps of the consistency part that tear under Haswell alone,
    trained again under SkylakeX (`./results/kernels/skylakex.sh`), are Table 1's models bit
    for bit (the same parameters' fingerprint), of the same training, made under SkylakeX
    with one thread; right, as Table 1's records are, and torn under Haswell."""
    folders = sorted((ROOT / "results" / "kernels" / "skylakex").glob("*-seed*"))
    assert [f.name for f in folders] == ["ms-e2c-3-mean-consistency-40-seed0",
                                         "ms-e2c-7-mean-seed2"]
    for folder in folders:
        table1 = ROOT / "results" / "table1" / folder.name
        mine, theirs = (json.loads((f / "metrics.json").read_text()) for f in (folder, table1))
        assert json.loads((folder / "figures.json").read_text())["model"] == \
            json.loads((table1 / "figures.json").read_text())["model"] == theirs["model"]
        assert runs.Training.of_record(mine["training"]) == runs.Training.of_record(
            theirs["training"])
        assert mine["machine"]["blas"] == {**mine["machine"]["blas"], "kernel": "SkylakeX",
                                           "threads": 1}
        haswell = ROOT / "results" / "kernels" / "consistency" / "Haswell" / folder.name
        assert runs._right(mine) and runs._right(theirs)
        assert not runs._right(json.loads((haswell / "metrics.json").read_text()))
    assert ("come out with Table 1's parameters bit for bit (the model fingerprint of each "
            "`figures.json`): those two records were made under SkylakeX, and each of the two "
            "maps is right under two of the three kernels and torn under Haswell") in " ".join(
                kernels_section().split())


def test_the_long_rows_closest_order_is_made_again_under_sandybridge():
    """docs/results.md's table of the long means-decoded rows' closest seed under Sandybridge
    (`./results/kernels/long.sh`): a row for each of its models, the cells its Table 1 record's
    and its Sandybridge record's state / next state loss and affine R², the Sandybridge one
    made under that kernel with one thread, of the same training; and E2C ahead of ms-E2C(5)
    one step ahead under both kernels, as the page says."""
    text = (ROOT / "docs" / "results.md").read_text()
    section = text[text.index("## Under another BLAS kernel"):text.index("## The stability")]
    cell = r"(\d+\.\d\d) / (\d+\.\d\d), (\d\.\d{3})"
    rows = re.findall(rf"^\| ([^|]+?), seed 2 \| {cell} \| {cell} \|$", section, re.M)
    made = {p.parent.name for p in
            (ROOT / "results" / "kernels" / "Sandybridge").glob("*-seed2/metrics.json")}
    assert {f"{runs._slug(name)}-seed2" for name, *_ in rows} == made and len(made) == 2
    next_state, moves = {}, []
    for name, *printed in rows:
        folders = [ROOT / "results" / "table1" / f"{runs._slug(name)}-seed2",
                   ROOT / "results" / "kernels" / "Sandybridge" / f"{runs._slug(name)}-seed2"]
        records = [json.loads((f / "metrics.json").read_text()) for f in folders]
        for i, m in enumerate(records):
            assert printed[3 * i:3 * i + 3] == [f"{m['state_loss']['mean']:.2f}",
                                                f"{m['next_state_loss']['mean']:.2f}",
                                                f"{m['affine_r2']:.3f}"], (name, folders[i])
        assert records[1]["machine"]["blas"]["kernel"] == "Sandybridge"
        assert records[1]["machine"]["blas"]["threads"] == 1
        assert runs.Training.of_record(records[1]["training"]) == runs.Training.of_record(
            records[0]["training"]), name
        next_state[name.split(",")[0]] = [m["next_state_loss"]["mean"] for m in records]
        moves += [abs(records[0][k]["mean"] - records[1][k]["mean"])
                  for k in ("state_loss", "next_state_loss")]
    gaps = [b - a for a, b in zip(next_state["E2C"], next_state["ms-E2C(5)"])]
    assert "the kernel moves each loss by {:.2f} to {:.2f} nats".format(
        min(moves), max(moves)) in " ".join(section.split())
    assert all(g > 0 for g in gaps), gaps
    assert "E2C stays ahead of ms-E2C(5) one step ahead under both kernels, by {:.2f} and " \
           "{:.2f} nats".format(*gaps) in " ".join(section.split())


def test_the_spreads_band_is_made_from_its_committed_records_and_the_readme_gives_it():
    """results/spread/spread.json: each number's band is the min and max over the per-seed,
    per-kernel records it names, a map counted right when both measures exceed 0.95; the
    README's band table gives those bands and counts."""
    spread = json.loads((ROOT / "results" / "spread" / "spread.json").read_text())
    readme = (ROOT / "README.md").read_text()
    band = r"(\d+\.\d+) to (\d+\.\d+)"
    rows = {row[0]: row[1:] for row in re.findall(
        rf"^\| ([^|]+?) \| {band} \| {band} \| {band} \| (\d+) of (\d+) \|", readme, re.M)}
    assert list(rows) == list(spread) == ["E2C", "ms-E2C(5)"]
    for name, entry in spread.items():
        records = [json.loads(path.read_text()) for kernel in entry["runs"]
                   for path in sorted((ROOT / "results" / "spread" / kernel).glob(
                       f"{runs._slug(name)}-seed*/metrics.json"))]
        assert len(records) == entry["of"] == 20
        for key in ("state_loss", "next_state_loss"):
            values = [r[key]["mean"] for r in records]
            assert entry["band"][key] == [min(values), max(values)], (name, key)
        for key in ("unfolded", "affine_r2"):
            values = [r[key] for r in records]
            assert entry["band"][key] == [min(values), max(values)], (name, key)
        assert entry["right_maps"] == sum(r["unfolded"] > 0.95 and r["affine_r2"] > 0.95
                                          for r in records)
        seconds = [r["seconds"] for r in records]
        assert entry["minutes"] == pytest.approx([min(seconds) / 60, max(seconds) / 60,
                                                  sum(seconds) / 60], rel=1e-12), name
        assert {r["machine"]["blas"]["kernel"] for r in records} == set(entry["runs"])
        assert all(r["machine"]["blas"]["threads"] == 1 for r in records)
        printed = rows[name]
        assert printed[:6] == tuple(f"{entry['band'][key][i]:.{digits}f}" for key, digits in
                                    (("state_loss", 2), ("next_state_loss", 2), ("affine_r2", 3))
                                    for i in (0, 1)), name
        assert printed[6:] == (str(entry["right_maps"]), str(entry["of"])), name


HELD_OUT = ROOT / "results" / "heldout"


def test_the_held_out_rates_are_made_from_their_records_and_the_readme_gives_them():
    """results/heldout (`spread --seeds held-out --kernels Haswell --out results/heldout`): a
    whole record of the main job's training for each model and held-out seed, made under
    Haswell with one BLAS thread, so a clone trains nothing; spread.json's rate of right maps,
    Wilson's interval, wrong seeds and bands are those of the records; the README's table and
    docs/results.md give the same rates, intervals and wrong seeds."""
    seeds = list(runs.HELD_OUT_SEEDS)
    plan = committed_plan(runs.MAIN_ROWS, seeds, runs.MAIN_STEPS, "results/heldout/Haswell",
                          tasks=None, kernel="Haswell", threads=1)
    assert (plan.runs, plan.trains) == ([], False)
    table = json.loads((HELD_OUT / "spread.json").read_text())
    assert list(table) == ["E2C", "ms-E2C(5)"]
    readme = (ROOT / "README.md").read_text()
    results = (ROOT / "docs" / "results.md").read_text()
    band = r"(\d+\.\d+) to (\d+\.\d+)"
    printed = {row[0]: row[1:] for row in re.findall(
        rf"^\| ([^|]+?) \| (\d+) of (\d+) \| (\d+) to (\d+) % \| {band} \| {band} \| ([^|]+) \|$",
        readme, re.M)}
    assert list(printed) == list(table)
    for name, entry in table.items():
        records = [json.loads((HELD_OUT / "Haswell" / f"{runs._slug(name)}-seed{s}" /
                               "metrics.json").read_text()) for s in seeds]
        assert all(r["machine"]["blas"]["kernel"] == "Haswell" and
                   r["machine"]["blas"]["threads"] == 1 for r in records), name
        right = [r for r in records if r["unfolded"] > 0.95 and r["affine_r2"] > 0.95]
        wrong = [s for s, r in zip(seeds, records) if r not in right]
        assert (entry["right_maps"], entry["of"]) == (len(right), 20), name
        assert entry["interval"] == pytest.approx(runs.wilson(len(right), 20), abs=1e-12)
        assert entry["wrong"] == [["Haswell", s] for s in wrong], name
        for key in ("state_loss", "affine_r2"):
            values = [r[key]["mean"] if key == "state_loss" else r[key] for r in right]
            assert entry["band_right"][key] == [min(values), max(values)], (name, key)
        low, high = (round(100 * x) for x in entry["interval"])
        said = printed[name]
        assert said[:4] == (str(len(right)), "20", str(low), str(high)), name
        assert said[4:8] == tuple(f"{entry['band_right'][key][i]:.{d}f}" for key, d in
                                  (("state_loss", 2), ("affine_r2", 3)) for i in (0, 1)), name
        assert said[8] == ("none" if not wrong else ", ".join(
            f"seed {s} (unfolded {r['unfolded']:.3f}, R² {r['affine_r2']:.3f})"
            for s, r in zip(seeds, records) if s in wrong)), name
        assert (f"{name}: {len(right)} of 20 held-out seeds ({low} to {high} %" in results), name
    assert (HELD_OUT / "wrong_maps.png").exists() == any(e["wrong"] for e in table.values())


def test_the_readme_says_which_records_name_their_machine():
    """The README's count of results/table1's model records that name their machine, and of
    those that name none, is the records' own; every record that names one names the same
    CPU, numpy and OpenBLAS as the README, and a kernel it names; and every model record of
    the five folders the README says name their machine does."""
    readme = " ".join((ROOT / "README.md").read_text().split())
    records = [json.loads(p.read_text()) for p in sorted((ROOT / "results").glob("*/*/metrics.json"))
               + sorted((ROOT / "results").glob("*/*/*/metrics.json"))]
    table1 = [json.loads(p.read_text()) for p in sorted(
        (ROOT / "results" / "table1").glob("*-seed*/metrics.json"))]
    named = sum("machine" in r for r in table1)
    assert f"{named} of {len(table1)} name their machine" in readme
    assert f"the {len(table1) - named} others" in readme
    machines = {(r["machine"]["cpu"], r["machine"]["numpy"], r["machine"]["blas"]["version"][:6],
                 r["machine"]["blas"]["kernel"]) for r in records if "machine" in r}
    assert {m[:3] for m in machines} == {("AMD EPYC", "2.4.6", "0.3.31")}
    assert "AMD EPYC" in readme and "numpy 2.4.6" in readme and "OpenBLAS 0.3.31" in readme
    assert {m[3] for m in machines} == {"Haswell", "Sandybridge", "SkylakeX"}
    assert "the Haswell, Sandybridge or SkylakeX kernel" in readme
    named_folders = ["main", "spread", "heldout", "lab", "kernels"]
    assert f"Every model record of {', '.join(f'`results/{d}`' for d in named_folders[:-1])} and " \
           f"`results/{named_folders[-1]}` names its machine" in readme
    for folder in named_folders:
        models = [p for p in (ROOT / "results" / folder).rglob("metrics.json")
                  if (p.parent / "command.txt").exists()]
        assert models and all("machine" in json.loads(p.read_text()) for p in models), folder
