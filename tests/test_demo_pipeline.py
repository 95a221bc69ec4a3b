"""`make demo` (pipelines/demo.py): its command lines parse, and its second part (the committed
experiment policies on a fresh hard scene) is skipped in one line while they are absent."""

from __future__ import annotations

import json
from pathlib import Path

from test_experiment_pipeline import _command, load_pipeline

ROOT = Path(__file__).resolve().parents[1]


def _demo():
    return load_pipeline("demo")


def _parse(argv):
    _, cmd, args = _command(argv)
    assert cmd is not None, argv
    cmd.make_context(argv[1], list(args), resilient_parsing=False)  # raises on a bad option/value


def test_every_demo_step_parses_with_its_cli():
    mod = _demo()
    p = mod.settings()
    for _, argv in mod.steps(p):
        _parse(argv)
    runs = [{"name": f"rl_s{s}_seed{k}", "s": float(s)} for s in (1, 3) for k in range(3)]
    extra = mod.experiment_policy_steps(p, runs, p["experiment_policies"]["pso"])
    for _, argv in extra:
        _parse(argv)
    (ev,) = [a for _, a in extra if a[1] == "evaluate"]
    pols = [ev[i + 1] for i, a in enumerate(ev) if a == "--policy"]
    assert sum(x.startswith("RL=") for x in pols) == 6 and "static:openvins" in pols
    assert sum(x.endswith(".yaml") for x in pols) == 2
    synth = next(a for _, a in extra if a[1] == "synth")
    assert synth[synth.index("--difficulty") + 1] == "hard" and synth[synth.index("--size") + 1] == "640"


def test_fresh_scene_seed_is_one_no_experiment_uses():
    exp = load_pipeline("experiment")
    used = set()
    for tiny in (False, True):
        for _, argv in exp.steps(exp.settings(tiny)):
            if argv[1] == "synth":
                used.add(int(argv[argv.index("--seed") + 1]))
    q = _demo().settings()["experiment_policies"]
    assert int(q["seed"]) not in used | {7}   # 7: the hard-scene calibration (docs/fixtures.md)


def test_its_split_is_the_fresh_scene_and_its_env_the_experiments():
    from vo_rl.rl.train import load_train_config

    mod = _demo()
    q = mod.settings()["experiment_policies"]
    demo = load_train_config(ROOT / mod.CONFIG, q["section"])
    exp = load_train_config(ROOT / "configs" / "experiment.yaml", "train")
    assert demo.splits.test == (f"{q['env']}/*",) and demo.splits.train == ()
    assert demo.env == exp.env     # the policies are scored in the env they were trained in


def test_absent_policies_skip_in_one_line(tmp_path, monkeypatch):
    mod = _demo()
    p = mod.settings()
    p["experiment_policies"] = dict(p["experiment_policies"], policies=str(tmp_path / "policies"))
    runs, _pso, why = mod.committed_policies(p)
    assert runs == [] and "not found" in why and "\n" not in why
    (tmp_path / "policies").mkdir()
    (tmp_path / "policies" / "policies.json").write_text(json.dumps({"runs": [{"name": "rl_s3_seed0", "s": 3.0}]}))
    runs, _, why = mod.committed_policies(p)
    assert why == "" and [r["name"] for r in runs] == ["rl_s3_seed0"]
