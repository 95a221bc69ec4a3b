"""`make experiment` (pipelines/experiment.py): its command lines parse, its config sections hold.

The full run is long; these tests check what can go wrong before it starts: every step's argv is
accepted by the CLI it calls (options exist, values convert), the training section used at each s
sets that s, the stores and runs the steps name are the ones later steps read, and --tiny changes
the size, not the protocol.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import click
import pytest
import typer

ROOT = Path(__file__).resolve().parents[1]


def load_pipeline(name: str):
    """``pipelines/<name>.py`` as a module (the pipelines are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"{name}_pipeline", ROOT / "pipelines" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _pipeline():
    return load_pipeline("experiment")


def _command(argv):
    from vo_data.cli import app as data_app
    from vo_rl.cli import app as rl_app
    from vo_rl.cli import expand_multi_value

    app = {"vo-data": data_app, "vo-rl": rl_app}[argv[0]]
    group = typer.main.get_command(app)
    args = expand_multi_value(argv[1:]) if argv[0] == "vo-rl" else argv[1:]
    return group, group.get_command(click.Context(group), args[0]), args[1:]


def _synth_has_difficulty() -> bool:
    _group, cmd, _ = _command(["vo-data", "synth"])
    return any("--difficulty" in p.opts for p in cmd.params)


@pytest.mark.parametrize("tiny", [False, True])
@pytest.mark.parametrize("difficulty", ["hard", "easy"])
def test_every_step_parses_with_its_cli(tiny, difficulty):
    mod = _pipeline()
    p = mod.settings(tiny, overrides=[f"difficulty={difficulty}"])
    steps = mod.steps(p)
    if difficulty == "hard" and not _synth_has_difficulty():
        pytest.skip("vo-data synth --difficulty is not on this branch yet (issue 14, part 2)")
    for title, argv in steps:
        _, cmd, args = _command(argv)
        assert cmd is not None, (title, argv)
        cmd.make_context(argv[1], list(args), resilient_parsing=False)  # raises on a bad option/value
        if argv[1] == "synth":
            assert ("--difficulty" in argv) == (difficulty != "easy")


def test_sections_set_the_s_of_each_run():
    from vo_rl.rl.train import load_train_config

    mod = _pipeline()
    for tiny in (False, True):
        p = mod.settings(tiny)
        for s, section in p["sections"].items():
            cfg = load_train_config(ROOT / p["config"], section)
            assert cfg.env.reward.s == float(s)
            assert cfg.splits.train and cfg.splits.test
    full, tiny = (load_train_config(ROOT / mod.CONFIG, sec) for sec in ("s3", "tiny_s3"))
    assert tiny.total_steps < full.total_steps and tiny.ppo.n_steps <= full.ppo.n_steps


def test_steps_read_what_earlier_steps_write():
    mod = _pipeline()
    p = mod.settings(True)
    steps = mod.steps(p)
    written: set[str] = set()
    for _, argv in steps:
        cmd = argv[1]
        if cmd == "synth":
            written.add(argv[2])
        elif cmd in ("convert", "upsample"):
            assert argv[2] in written
            written.add(argv[3])
        elif cmd in ("augment", "embed"):
            assert argv[2] in written
        if "--data" in argv:
            for i, a in enumerate(argv):
                if a == "--data":
                    assert argv[i + 1] in written
        if cmd in ("train", "pretrain-encoder"):
            written.add(argv[argv.index("--out") + 1])
        if cmd == "train":
            assert argv[argv.index("--encoder") + 1] in written
            if p.get("rl_init") == "pso":  # the PSO result of the run's own s, written before
                start = argv[argv.index("--init-action") + 1]
                assert start in written and f"pso_s{_section_s(p, argv):g}." in start
        if cmd == "pso":
            written.add(argv[argv.index("--out") + 1])
        if cmd == "headroom":
            refs = [argv[i + 1] for i, a in enumerate(argv) if a == "--reference"]
            assert all(x in written for x in refs if x.endswith(".yaml"))
        if cmd == "evaluate":
            pols = [argv[i + 1].split("=", 1)[-1] for i, a in enumerate(argv) if a == "--policy"]
            assert all(x in written for x in pols if not x.startswith("static:"))
            assert sum(x.startswith(p["runs_dir"]) for x in pols) == len(p["s"]) * len(p["rl_seeds"])
            written.add(argv[argv.index("--out") + 1])
        if cmd == "headroom":
            written.add(argv[argv.index("--out") + 1])
        if cmd == "probe":
            assert argv[argv.index("--encoder") + 1] in written
        if cmd == "report":
            assert argv[argv.index("--out") + 1] == p["results_dir"]
            inputs = [argv[i + 1] for i, a in enumerate(argv) if a in ("--evaluation", "--run", "--pso", "--headroom")]
            assert inputs and all(x in written for x in inputs)
            assert sum(a == "--run" for a in argv) == len(p["s"]) * len(p["rl_seeds"])
    names = [argv[1] for _, argv in steps]
    assert names.count("headroom") == 2 and names[-4:] == ["evaluate", "probe", "report", "evaluate"]
    # the test split is what the report collects; the training split comes after it, as a diagnostic
    splits = [argv[argv.index("--split") + 1] for _, argv in steps if argv[1] == "evaluate"]
    outs = [argv[argv.index("--out") + 1] for _, argv in steps if argv[1] == "evaluate"]
    assert splits == ["test", "train"] and len(set(outs)) == 2


def _section_s(p: dict, argv: list[str]) -> float:
    section = argv[argv.index("--section") + 1]
    return next(float(s) for s, sec in p["sections"].items() if sec == section)


def test_pso_budget_per_s_and_the_policies_start():
    mod = _pipeline()
    p = mod.settings(False)
    assert p["rl_init"] == "pso"
    assert mod.pso_budget(p, 1.0) == (40, 8) and mod.pso_budget(p, 3.0) == (240, 24)
    assert mod.pso_budget(mod.settings(True), 3.0) == (4, 2)  # one entry for every s
    with pytest.raises(SystemExit, match="no entry for s = 2"):
        mod.pso_budget(p, 2.0)
    centre = mod.steps(mod.settings(False, overrides=["rl_init=''"]))
    assert not any("--init-action" in argv for _, argv in centre)
    with pytest.raises(SystemExit, match="rl_init"):
        mod.steps(mod.settings(False, overrides=["rl_init=centre"]))


def test_tiny_keeps_the_protocol():
    mod = _pipeline()
    full, tiny = mod.steps(mod.settings(False)), mod.steps(mod.settings(True))
    kinds = lambda steps: sorted({argv[1] for _, argv in steps})
    assert kinds(full) == kinds(tiny)
    assert sum(argv[1] == "train" for _, argv in full) == 6   # s = 1, 3 x three seeds


def test_bad_override_is_one_line():
    mod = _pipeline()
    with pytest.raises(SystemExit, match="--set nope=1"):
        mod.settings(False, overrides=["nope=1"])
