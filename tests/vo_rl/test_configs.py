"""Configs shipped with the package: the same files as the repository's configs/, found from any
directory by path (configs/...) or by preset name; a non-editable wheel install works from an empty
folder (slow)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from vo_data.errors import UserError
from vo_rl import configs

REPO = Path(__file__).resolve().parents[2]


def test_packaged_configs_are_the_repositorys():
    repo = sorted(p.relative_to(REPO / "configs") for p in (REPO / "configs").rglob("*.yaml")
                  if not p.name.endswith(".local.yaml"))
    shipped = sorted(p.relative_to(configs.packaged_dir()) for p in configs.packaged_dir().rglob("*.yaml"))
    assert repo == shipped  # every config in configs/ ships (add a link in vo_rl/configs when adding one)
    for rel in repo:
        assert (configs.packaged_dir() / rel).read_bytes() == (REPO / "configs" / rel).read_bytes()


def test_resolution_from_another_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert configs.resolve_config(None, "train.yaml") == configs.packaged("train.yaml")
    assert configs.resolve_config("configs/train.yaml", "train.yaml") == configs.packaged("train.yaml")
    assert configs.resolve_preset("euroc") == configs.packaged("frontend/euroc.yaml")
    assert configs.resolve_preset("configs/frontend/tum_vi.yaml") == configs.packaged("frontend/tum_vi.yaml")
    own = tmp_path / "configs" / "train.yaml"  # a file of the user's own wins over the packaged one
    own.parent.mkdir()
    own.write_text("train: {}\n")
    assert configs.resolve_config("configs/train.yaml", "train.yaml") == Path("configs/train.yaml")
    with pytest.raises(UserError, match="nope.yaml: config file not found"):
        configs.resolve_config("nope.yaml", "train.yaml")
    with pytest.raises(UserError, match="no such preset; expected one of .*'euroc'"):
        configs.resolve_preset("eurocc")


def test_train_config_and_static_presets_load_from_an_empty_directory(tmp_path, monkeypatch):
    from vo_rl.baselines.presets import static_params
    from vo_rl.rl.train import load_train_config

    monkeypatch.chdir(tmp_path)
    cfg = load_train_config(configs.resolve_config(None, "train.yaml"), "demo")
    assert cfg.total_steps == 4096
    assert static_params("euroc").fast_threshold == static_params("configs/frontend/euroc.yaml").fast_threshold


@pytest.mark.long
def test_wheel_install_runs_from_an_empty_directory(tmp_path):
    """Build the wheel, install it (not editable) into a fresh venv whose dependencies come from
    this one, and run the commands from an empty folder."""
    import site
    import sysconfig

    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(dist), str(REPO)], check=True, capture_output=True)
    wheel = next(dist.glob("vo_adapt-*.whl"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    # the dependencies of this venv, as a plain path: its .pth files (the editable vo_rl) stay unread
    deps = [p for p in site.getsitepackages() + [sysconfig.get_paths()["purelib"]] if Path(p).is_dir()]
    Path(purelib, "deps.pth").write_text("\n".join(dict.fromkeys(deps)) + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q",
                    str(wheel)], check=True, capture_output=True)
    work = tmp_path / "empty"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env['PATH']}"

    def run(*args: str) -> str:
        res = subprocess.run(list(args), cwd=work, env=env, capture_output=True, text=True)
        assert res.returncode == 0, (args, res.stderr[-2000:])
        return res.stdout

    where = run(str(py), "-c", "import vo_rl, vo_data; print(vo_rl.__file__); print(vo_data.__file__)")
    assert all(str(venv) in line for line in where.split()), where  # the wheel's code, not the repo's
    assert "train" in run("vo-rl", "--help")
    run("vo-data", "synth", "raw", "--trajectories", "1", "--frames", "12", "--size", "64", "--quiet")
    run("vo-data", "convert", "raw", "store.zarr")
    run("vo-data", "augment", "store.zarr")
    run("vo-rl", "track", "store.zarr", "--trajectory", "Fixture/Data_easy/P000", "--preset", "euroc",
        "--frames", "4")
    run("vo-rl", "track", "store.zarr", "--trajectory", "Fixture/Data_easy/P000", "--preset",
        "configs/frontend/euroc.yaml", "--frames", "4")
    run("vo-rl", "pretrain-encoder", "store.zarr", "--out", "enc", "--steps", "40", "--quiet")
    out = run("vo-rl", "train", "--data", "store.zarr", "--out", "run", "--section", "demo",
              "--total-steps", "64", "--n-envs", "1", "--dummy-vec-env", "--encoder", "enc", "--quiet")
    assert "model.zip" in out and (work / "run" / "model.zip").is_file()
