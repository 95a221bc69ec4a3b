"""Benchmark of the training environment and of PPO training throughput.

1. Env step time against the bare frontend on the same frames and actions: the env (regime
   stream reads with prefetch, cached embeddings, reward) is stepped with a fixed seeded action
   sequence; then a bare ``KLTFrontend`` runs ``update`` on exactly the frames the env processed
   (preloaded into memory) with the same parameters. Goal: env / bare <= 1.25. Also printed:
   the CPU of the loader's chunk reads per array (flow, images, mask, embeddings): the same
   chunks read again one at a time after the timed steps.
2. Training transitions per second of ``vo-rl train``'s PPO (paper hyperparameters except
   n_envs, and batch = one rollout) with n workers x ``--envs-per-worker`` envs each (1 worker:
   all envs in the learner's process, DummyVecEnv; n > 1: ``GroupedSubprocVecEnv``, spawn),
   against the ideal ``min(workers, cores) / env step time``. Goal: >= 0.8 (issue 13). The env
   step is timed again after the training runs, and the ratios are printed a second time against
   the mean of the two timings, which a shared host's drift in speed moves less.
   Also printed: the env step's CPU time over all its threads (the loader's prefetch thread
   decodes chunks next to the frontend: on n busy cores each worker pays it too, so
   ``n / env CPU`` is the ceiling with n workers on n cores) and the learner's CPU time per
   transition (rollout forwards, buffers, the PPO update: the serial share, since the learner
   waits while the workers step). From those two, the projection to 16 cores (Amdahl:
   ``1 / (env CPU / 16 + learner CPU)``) and the cost of 5e7 transitions.
3. The learner alone at the paper's layout (``configs/train.yaml``: 256 envs x 128 steps, batch
   2048): PPO over 256 :class:`ReplayEnv` envs (the training env's spaces, observations drawn
   once, microseconds a step), so the forwards run on batches of 256 as on a 16-worker x 16-env
   machine; its CPU per transition is the serial share of a second 16-core projection
   (``--no-learner`` skips it, ~15 s).

Prints peak RSS (this process and its children) and the load average. Small defaults finish in
a few minutes on an idle 2-core machine; ``--size 640 --steps 2000`` is closer to TartanAirV2.
The fixture is re-rendered to ``--rate-hz`` (default 20 Hz; 10 keeps the converted store, the
fixture of the earlier figures in docs/training.md). ``--store S --encoder E`` reuse a store
(with ``vo-rl embed`` embeddings of encoder E) instead of building the fixture.

    .venv/bin/python benchmarks/bench_env.py [--size 128] [--frames 60] [--steps 600]
        [--rate-hz 20] [--train-steps 2048] [--envs-per-worker 4] [--no-train] [--store S --encoder E]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def build_store(root: Path, size: int, frames: int, trajectories: int, rate_hz: float) -> str:
    """The fixture: synthetic 10 Hz trajectories converted (``vo-data convert``), re-rendered to
    ``rate_hz`` unless that is 10 (``vo-data upsample``), then augmented into the regime streams:
    the stages an experiment's stores go through."""
    from vo_data.stages.augment import AugmentConfig, augment
    from vo_data.stages.convert import ConvertConfig, convert
    from vo_data.stages.upsample import UpsampleConfig, upsample
    from vo_data.synth.writer import SynthConfig, write_synth

    store = root / "store.zarr"
    write_synth(root / "raw", SynthConfig(env="Bench", trajectories=trajectories, frames=frames, size=size,
                                          rate_hz=10.0, seed=0), progress=False)
    convert(root / "raw", store, ConvertConfig(), show_progress=False)
    if rate_hz != 10.0:
        store, converted = root / f"store_{rate_hz:g}hz.zarr", store
        upsample(converted, store, UpsampleConfig(rate_hz=rate_hz), show_progress=False)
    augment(store, AugmentConfig(), show_progress=False)
    return str(store)


def _actions(steps: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # a sensible operating range (low-to-mid FAST thresholds), not uniform noise over the grid
    return np.column_stack([rng.uniform(-1, -0.3, steps), rng.uniform(-1, 1, steps),
                            rng.uniform(-1, 1, steps)]).astype(np.float32)


def _plan(refs, enc_dir: str, enc_id: str, actions: np.ndarray, seed: int) -> list:
    """[(trajectory, frame, regime, action)] an env seeded ``seed`` processes for ``actions``."""
    from vo_rl.rl.env import EnvConfig, FrontendEnv

    env = FrontendEnv(refs, EnvConfig(), seed=seed, encoder_dir=enc_dir, encoder_id=enc_id)
    _, info = env.reset(seed=seed)
    plan = []
    for a in actions:
        plan.append((info["trajectory"], info["frame"], info["regime"], a))
        _, _, _, trunc, step_info = env.step(a)
        if trunc:
            _, info = env.reset()
        else:
            info = {"trajectory": step_info["trajectory"], "frame": step_info["frame"] + 1,
                    "regime": env._frame.regime.value}
    env.close()
    return plan


class ChunkLoads:
    """Records every chunk the loader reads (``ChunkReader._load``: the prefetch thread's work)
    while active; :meth:`replay_cpu` then reads the same chunks again, one at a time in this thread,
    and returns the process CPU time per array (``flow_px``, ``images``, ...). Replayed rather than
    timed in place because zarr decodes on its own threads, next to the stepping thread."""

    def __init__(self) -> None:
        self.loads: list = []

    def __enter__(self) -> "ChunkLoads":
        from vo_data.store import ChunkReader

        self._orig = orig = ChunkReader._load
        loads = self.loads

        def recorded(reader, k):
            loads.append((reader._array, k))
            return orig(reader, k)

        ChunkReader._load = recorded
        return self

    def __exit__(self, *exc) -> None:
        from vo_data.store import ChunkReader

        ChunkReader._load = self._orig

    def replay_cpu(self) -> dict[str, float]:
        from vo_data.store import read_chunk

        cpu: dict[str, float] = {}
        for arr, k in self.loads:
            parts = arr.path.split("/")
            key = next((p for p in ("embed", "images") if p in parts), parts[-1])
            c0 = time.process_time()
            read_chunk(arr, k)
            cpu[key] = cpu.get(key, 0.0) + time.process_time() - c0
        return cpu


def bench_env(store: str, enc_dir: str, enc_id: str, steps: int, block: int, seed: int = 0) -> dict:
    """Env vs bare frontend on the same frames and actions.

    The two run interleaved in blocks of ``block`` steps (env block, then the bare frontend on the
    same frames, each keeping its own state), so both see the same background load on a shared
    machine; the sums of the block times are compared.
    """
    from vo_data import store as vstore
    from vo_rl.scoring import params as P
    from vo_rl.rl.env import EnvConfig, FrontendEnv
    from vo_rl.frontend import KLTFrontend
    from vo_rl.streams.splits import SplitConfig, resolve_split

    # OpenCV on one thread, as in every training worker (``train._make_env(single_thread=True)``):
    # with its default pool it would run the frontend's image operations on the second core,
    # which n workers on n cores do not have, and its helper threads' CPU would count as the env's.
    cv2.setNumThreads(1)
    refs = resolve_split([store], SplitConfig(), "train")
    actions = _actions(steps, seed)
    _plan(refs, enc_dir, enc_id, actions[:30], seed + 1)       # warm-up: numba, page cache
    plan = _plan(refs, enc_dir, enc_id, actions, seed)
    root = vstore.open_store(store)
    frames = [np.asarray(root[k][f"images/{reg}"][f]) for k, f, reg, _ in plan]
    params = [P.params_from_action(a) for *_, a in plan]
    fe = {r.key: KLTFrontend(EnvConfig().frontend, np.asarray(r.K)) for r in refs}
    with ChunkLoads() as loads:  # the chunks the loader reads, read again below
        env = FrontendEnv(refs, EnvConfig(), seed=seed, encoder_dir=enc_dir, encoder_id=enc_id)
        env.reset(seed=seed)
        env_s = bare_s = env_cpu = env_thread = 0.0
        for lo in range(0, steps, block):
            hi = min(lo + block, steps)
            t0, c0, th0 = time.perf_counter(), time.process_time(), time.thread_time()
            for a in actions[lo:hi]:
                if env.step(a)[3]:
                    env.reset()
            env_s += time.perf_counter() - t0
            env_cpu += time.process_time() - c0  # all threads: the loader's prefetch included
            env_thread += time.thread_time() - th0  # the stepping thread alone
            t0 = time.perf_counter()
            for (k, f, _, _), gray, p in zip(plan[lo:hi], frames[lo:hi], params[lo:hi]):
                if f == 0:
                    fe[k].reset()
                fe[k].update(gray, p)
            bare_s += time.perf_counter() - t0
        assert env.live_embeddings == 0, "benchmark expects cached embeddings"
        env.close()
    cpu = loads.replay_cpu()
    reads = {k: v / steps * 1e3 for k, v in sorted(cpu.items(), key=lambda kv: -kv[1])}
    return {"steps": steps, "env_ms": env_s / steps * 1e3, "bare_ms": bare_s / steps * 1e3,
            "env_cpu_ms": env_cpu / steps * 1e3, "env_thread_ms": env_thread / steps * 1e3,
            "ratio": env_s / bare_s, "reads_ms": reads}


def bench_train(store: str, enc_dir: str, enc_id: str, workers: int, envs_per_worker: int,
                total: int) -> dict:
    """Steady-state PPO transitions/s and learner CPU per transition of the trainer's pieces (vec
    env, policy, callbacks): one warm-up rollout + update first (worker start, numba loading),
    then ``total`` (rounded up to whole rollouts) timed."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    from vo_rl.rl.callbacks import TorchThreads
    from vo_rl.rl.policy import PrivilegedCriticPolicy
    from vo_rl.rl.train import load_train_config, make_vec_env, ppo_kwargs
    from vo_rl.streams.splits import resolve_split

    n_envs = workers * envs_per_worker
    cfg = load_train_config(REPO / "configs" / "train.yaml", overrides={
        "n_envs": n_envs, "total_steps": total, "encoder": enc_dir, "workers": workers,
        "vec_env": "subproc" if workers > 1 else "dummy",
        "ppo": {"n_steps": 128, "batch_size": 128 * n_envs}})
    refs = resolve_split([store], cfg.splits, "train")
    vec = make_vec_env(refs, cfg, enc_dir, enc_id)
    try:
        model = PPO(PrivilegedCriticPolicy, vec, device="cpu", verbose=0, **ppo_kwargs(cfg))
        model.set_logger(Logger(None, []))  # no SB3 temp log folder
        threads = TorchThreads(cfg.torch_threads)
        model.learn(128 * n_envs, callback=threads)
        t0, c0 = time.perf_counter(), time.process_time()
        model.learn(total, callback=threads, reset_num_timesteps=False)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        n = model.num_timesteps - 128 * n_envs
        return {"tps": n / wall, "learner_cpu_ms": cpu / n * 1e3, "n_envs": n_envs}
    finally:
        vec.close()


class ReplayEnv(gym.Env):
    """Stand-in env for timing the learner alone: the training env's observation and action
    spaces, a fixed pool of observations drawn from them (seeded), reward 0, an episode end every
    ``period`` steps. A step costs microseconds, so PPO over these envs times only the learner's
    work: the batched forwards, the rollout buffer, GAE and the update."""

    def __init__(self, env_cfg, seed: int, period: int = 256) -> None:
        from vo_rl.rl.env import N_PARAMS, observation_space

        self.observation_space = observation_space(env_cfg)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (N_PARAMS,), np.float32)
        self.observation_space.seed(seed)
        self._pool = [self.observation_space.sample() for _ in range(16)]
        self._period = period
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return self._pool[0], {}

    def step(self, action):
        self._t += 1
        return self._pool[self._t % len(self._pool)], 0.0, False, self._t % self._period == 0, {}


def bench_learner() -> dict:
    """Learner CPU per transition at the paper's layout (``configs/train.yaml``: n_envs, n_steps,
    batch size, epochs, nets), on :class:`ReplayEnv` envs in one process: what the learner costs
    when the paper's 256 envs run on 16 workers (16 per worker), the serial share of the 16-core
    projection. One warm-up rollout + update, then one timed; the replay envs' own stepping (timed
    alone) is subtracted."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from vo_rl.rl.callbacks import TorchThreads
    from vo_rl.rl.policy import PrivilegedCriticPolicy
    from vo_rl.rl.train import load_train_config, ppo_kwargs

    cfg = load_train_config(REPO / "configs" / "train.yaml")
    per = cfg.n_envs * cfg.ppo.n_steps
    vec = VecMonitor(DummyVecEnv([lambda i=i: ReplayEnv(cfg.env, seed=i) for i in range(cfg.n_envs)]))
    model = PPO(PrivilegedCriticPolicy, vec, device="cpu", verbose=0, **ppo_kwargs(cfg))
    model.set_logger(Logger(None, []))
    threads = TorchThreads(cfg.torch_threads)
    model.learn(per, callback=threads)
    c0 = time.process_time()
    model.learn(per, callback=threads, reset_num_timesteps=False)
    cpu = time.process_time() - c0
    # the envs' own stepping (DummyVecEnv's loop: the workers' side); VecMonitor stays with the learner
    envs = vec.venv
    actions = np.zeros((cfg.n_envs, *envs.action_space.shape), np.float32)
    envs.reset()
    c1 = time.process_time()
    for _ in range(cfg.ppo.n_steps):
        envs.step(actions)
    env_cpu = time.process_time() - c1
    vec.close()
    return {"learner_cpu_ms": (cpu - env_cpu) / per * 1e3, "replay_env_ms": env_cpu / per * 1e3,
            "n_envs": cfg.n_envs, "n_steps": cfg.ppo.n_steps, "batch_size": cfg.ppo.batch_size,
            "n_epochs": cfg.ppo.n_epochs, "torch_threads": cfg.torch_threads}


def peak_rss_mb() -> tuple[float, float]:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return own, children


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=128, help="square image size, px")
    ap.add_argument("--frames", type=int, default=60, help="frames per trajectory (at 10 Hz)")
    ap.add_argument("--rate-hz", type=float, default=20.0,
                    help="the fixture's rate: 10 is the converted store (PNG-quantised flow), others "
                         "re-render it (vo-data upsample), as 6 of 7 frames of a 10/20/40 Hz experiment are")
    ap.add_argument("--trajectories", type=int, default=2)
    ap.add_argument("--steps", type=int, default=600, help="env steps timed")
    ap.add_argument("--block", type=int, default=20, help="steps per alternated env/bare block")
    ap.add_argument("--train-steps", type=int, default=2048, help="transitions per training run")
    ap.add_argument("--no-train", action="store_true", help="skip the training-throughput part")
    ap.add_argument("--no-learner", action="store_true",
                    help="skip timing the learner alone at the paper's layout (256 replay envs)")
    ap.add_argument("--envs-per-worker", type=int, default=4,
                    help="envs per worker process in the training runs (1: one env per process)")
    ap.add_argument("--workers", default="1,2", help="worker counts of the training runs")
    ap.add_argument("--store", help="existing store to use instead of building the fixture")
    ap.add_argument("--encoder", help="encoder dir whose embeddings --store holds (with --store)")
    args = ap.parse_args()
    if bool(args.store) != bool(args.encoder):
        ap.error("--store and --encoder go together")

    import torch

    from vo_rl.encoder.embed import embed_store
    from vo_rl.encoder.model import ImageEncoder, freeze, read_encoder_meta, save_encoder

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench_env_") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        if args.store:
            store, enc_dir = args.store, args.encoder
            enc_id = read_encoder_meta(enc_dir)["encoder_id"]
            print(f"store {store}, encoder {enc_id}; {cores} cores")
        else:
            store = build_store(tmp, args.size, args.frames, args.trajectories, args.rate_hz)
            torch.manual_seed(0)
            enc_dir = str(tmp / "enc")
            enc_id = save_encoder(freeze(ImageEncoder()), enc_dir)
            embed_store(store, enc_dir, show_progress=False)
            print(f"fixture: {args.trajectories} x {args.frames} frames at 10 Hz"
                  f"{'' if args.rate_hz == 10.0 else f', re-rendered to {args.rate_hz:g} Hz'}, {args.size}x{args.size} px "
                  f"(built in {time.perf_counter() - t0:.1f} s); {cores} cores")
        r = bench_env(store, enc_dir, enc_id, args.steps, args.block)
        print(f"env step       {r['env_ms']:7.3f} ms   bare frontend {r['bare_ms']:7.3f} ms   "
              f"ratio {r['ratio']:.3f}  (goal <= 1.25)")
        print(f"env step CPU   {r['env_thread_ms']:7.3f} ms in the stepping thread (= the step's wall "
              f"time on a quiet machine), {r['env_cpu_ms']:7.3f} ms with the loader's prefetch thread "
              f"(what one core pays per step when every core runs a worker)")
        print("chunk reads    " + ", ".join(f"{k} {v:.3f}" for k, v in r["reads_ms"].items())
              + f" ms CPU per step ({sum(r['reads_ms'].values()):.3f} in all: file read, checksum, "
              "decode; the prefetch thread's work, replayed alone)")
        if not args.no_train:
            step_s, cpu_s = r["env_ms"] / 1e3, r["env_cpu_ms"] / 1e3
            k = args.envs_per_worker
            runs = {}
            for workers in (int(w) for w in args.workers.split(",")):
                t = bench_train(store, enc_dir, enc_id, workers, k, args.train_steps)
                runs[workers] = t
                ideal = min(workers, cores) / step_s
                print(f"train {workers} worker{'s' if workers > 1 else ' '} x {k} envs  "
                      f"{t['tps']:8.1f} transitions/s   ideal {ideal:8.1f}   ratio {t['tps'] / ideal:.3f}  "
                      f"(goal >= 0.8; vs n / env CPU {t['tps'] * cpu_s / min(workers, cores):.3f})"
                      + (f";  learner CPU {t['learner_cpu_ms']:.3f} ms/transition" if workers > 1 else ""))
            # A shared host's speed drifts over minutes; timing the env step again after the
            # training runs brackets them, and the ratio against the two timings' mean is the one
            # that drift moves least.
            after_s = bench_env(store, enc_dir, enc_id, args.steps, args.block)["env_ms"] / 1e3
            step_mean = 0.5 * (step_s + after_s)
            print(f"env step again after the training runs {after_s * 1e3:7.3f} ms (before "
                  f"{step_s * 1e3:.3f}); against their mean: "
                  + ", ".join(f"{w} worker{'s' if w > 1 else ''} ratio {t['tps'] * step_mean / min(w, cores):.3f}"
                              for w, t in runs.items()))
            n_max = max(runs)
            serial = runs[n_max]["learner_cpu_ms"] / 1e3
            thread_s = r["env_thread_ms"] / 1e3
            for n in sorted({cores, 16}) if n_max > 1 else ():
                rate = 1.0 / (cpu_s / n + serial)
                print(f"projection {n:2d} free cores ({n} workers x {k} envs): {rate:8.1f} transitions/s"
                      f" = {rate * thread_s / n:.2f} of n / quiet env step, {rate * cpu_s / n:.2f} of "
                      f"n / env CPU; 5e7 transitions in {5e7 / rate / 3600:.1f} h (learner "
                      f"{serial * 1e3:.3f} ms/transition, from the {n_max}-worker run)")
            if not args.no_learner:
                lr = bench_learner()
                paper = lr["learner_cpu_ms"] / 1e3
                rate = 1.0 / (cpu_s / 16 + paper)
                print(f"learner at the paper's layout ({lr['n_envs']} envs x {lr['n_steps']} steps, batch "
                      f"{lr['batch_size']}, {lr['n_epochs']} epochs, torch_threads {lr['torch_threads']}; "
                      f"replay envs): {lr['learner_cpu_ms']:.3f} ms/transition (replay envs "
                      f"{lr['replay_env_ms']:.3f} ms, subtracted)")
                print(f"projection 16 free cores (16 workers x {lr['n_envs'] // 16} envs, that learner): "
                      f"{rate:8.1f} transitions/s; 5e7 transitions in {5e7 / rate / 3600:.1f} h")
            print(f"5e7 transitions at the measured {n_max}-worker rate: "
                  f"{5e7 / runs[n_max]['tps'] / 3600:.1f} h on {cores} cores (at this load)")
    own, children = peak_rss_mb()
    print(f"peak RSS: this process {own:.0f} MB, largest child {children:.0f} MB; load average "
          f"{load0:.2f} at start, {os.getloadavg()[0]:.2f} at end ({cores} cores)")


if __name__ == "__main__":
    main()
